"""Config of the `linear_test` policy (tests only)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim.optimizers import AdamConfig


@PreTrainedConfig.register_subclass("linear_test")
@dataclass
class LinearTestConfig(PreTrainedConfig):
    """Linear state -> action map; the smallest policy lerobot-eval can load from a directory."""

    # Never push this test policy anywhere.
    push_to_hub: bool = False
    # No statistics: identity normalization of every feature type.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY,
                                 "ENV": NormalizationMode.IDENTITY, "ACTION": NormalizationMode.IDENTITY}
    )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=1e-3)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if "observation.state" not in self.input_features or "action" not in self.output_features:
            raise ValueError("linear_test needs observation.state in and action out.")
