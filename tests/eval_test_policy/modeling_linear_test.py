"""The `linear_test` policy (tests only): action = clip(W @ state + b, -1, 1)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot.policies.pretrained import PreTrainedPolicy

from eval_test_policy.configuration_linear_test import LinearTestConfig


class LinearTestPolicy(PreTrainedPolicy):
    """One linear layer from observation.state to action."""

    config_class = LinearTestConfig
    name = "linear_test"

    def __init__(self, config: LinearTestConfig, **kwargs):
        super().__init__(config)
        state_dim = config.input_features["observation.state"].shape[0]
        action_dim = config.output_features["action"].shape[0]
        self.linear = nn.Linear(state_dim, action_dim)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        pass

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        loss = ((self.predict_action_chunk(batch)[:, 0] - batch["action"]) ** 2).mean()
        return loss, {}

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return torch.clamp(self.linear(batch["observation.state"]), -1.0, 1.0)[:, None]  # (B, 1, A)

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict_action_chunk(batch)[:, 0]  # (B, A)
