"""Network building blocks shared by the SAC expert and the FlowMPC world model."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from torch import nn


def mlp(
    in_dim: int,
    hidden_dims: Sequence[int],
    out_dim: int,
    activation: Callable[[], nn.Module] = nn.ReLU,
    layer_norm: bool = False,
    out_act: nn.Module | None = None,
) -> nn.Sequential:
    """Per width in ``hidden_dims``: Linear -> LayerNorm (if ``layer_norm``) -> ``activation()``; then a
    Linear to ``out_dim`` and ``out_act`` (if given). Maps (..., in_dim) -> (..., out_dim).

    The layers are created (and randomly initialised) in that order and indexed in it, so a seed fixes the
    weights and the state_dict keys are ``<i>.weight`` / ``<i>.bias`` by position.
    """
    if len(hidden_dims) < 1:
        raise ValueError(f"mlp needs at least one hidden layer, got hidden_dims={list(hidden_dims)}; "
                         "pass num_layers >= 1 (or a non-empty hidden_dims)")
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden_dims:
        layers.append(nn.Linear(d, h))
        if layer_norm:
            layers.append(nn.LayerNorm(h))
        layers.append(activation())
        d = h
    layers.append(nn.Linear(d, out_dim))
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)
