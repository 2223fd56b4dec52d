"""Network building blocks shared by the SAC expert, the FlowMPC world model and the FM policy: ``mlp``, its
batched ensemble ``MLPEnsemble`` (the SAC critics, the world model's Q heads) and ``lerp_parameters_`` (the
moving averages of target networks and of the FM's weights)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn


def _check_hidden(builder: str, hidden_dims: Sequence[int]) -> None:
    if len(hidden_dims) < 1:
        raise ValueError(f"{builder} needs at least one hidden layer, got hidden_dims={list(hidden_dims)}; "
                         "pass num_layers >= 1 (or a non-empty hidden_dims)")


@torch.no_grad()
def lerp_parameters_(target: nn.Module, source: nn.Module, weight: float) -> None:
    """In place, per parameter: theta_target <- (1 - weight) * theta_target + weight * theta_source.

    ``target`` and ``source`` must have the same architecture (e.g. one a ``copy.deepcopy`` of the other).
    """
    for p, p_t in zip(source.parameters(), target.parameters(), strict=True):
        p_t.lerp_(p, weight)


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
    _check_hidden("mlp", hidden_dims)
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


class EnsembleLinear(nn.Module):
    """``num`` independent linear layers applied in one batched matmul: (E, N, in) -> (E, N, out)."""

    def __init__(self, num: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(num, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init range, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)  # (E, N, in) @ (E, in, out) -> (E, N, out)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with a separate affine per ensemble member: (E, N, H) -> (E, N, H)."""

    def __init__(self, num: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num, 1, dim))
        self.bias = nn.Parameter(torch.zeros(num, 1, dim))
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        return nn.functional.layer_norm(x, (self.dim,)) * self.weight + self.bias


class MLPEnsemble(nn.Sequential):
    """``num`` copies of ``mlp(in_dim, hidden_dims, out_dim, activation, layer_norm)`` evaluated together, one
    batched matmul per layer: (..., in_dim) -> (num, ..., out_dim).

    Layer ``i`` is the ensemble of layer ``i`` of ``mlp`` (EnsembleLinear for Linear, EnsembleLayerNorm for
    LayerNorm), so the state_dict keys are ``<i>.weight`` / ``<i>.bias`` with the members stacked first; a
    seed gives every member the initialisation range of ``nn.Linear``. ``from_mlps`` stacks trained ones.
    """

    def __init__(
        self,
        num: int,
        in_dim: int,
        hidden_dims: Sequence[int],
        out_dim: int,
        activation: Callable[[], nn.Module] = nn.ReLU,
        layer_norm: bool = False,
    ):
        _check_hidden("MLPEnsemble", hidden_dims)
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden_dims:
            layers.append(EnsembleLinear(num, d, h))
            if layer_norm:
                layers.append(EnsembleLayerNorm(num, h))
            layers.append(activation())
            d = h
        layers.append(EnsembleLinear(num, d, out_dim))
        super().__init__(*layers)
        self.num = num

    @classmethod
    def from_mlps(cls, mlps: Sequence[nn.Sequential]) -> MLPEnsemble:
        """The ensemble of independent ``mlp(...)`` modules of one architecture (their weights copied)."""
        first = list(mlps[0])
        linears = [m for m in first if isinstance(m, nn.Linear)]
        act = next(type(m) for m in first if not isinstance(m, (nn.Linear, nn.LayerNorm)))
        layer_norm = any(isinstance(m, nn.LayerNorm) for m in first)
        ens = cls(len(mlps), linears[0].in_features, [lin.out_features for lin in linears[:-1]],
                  linears[-1].out_features, act, layer_norm)
        with torch.no_grad():
            for i, member in enumerate(ens):
                if isinstance(member, EnsembleLinear):
                    member.weight.copy_(torch.stack([net[i].weight.T for net in mlps]))  # (E, in, out)
                    member.bias.copy_(torch.stack([net[i].bias for net in mlps]).unsqueeze(1))  # (E, 1, out)
                elif isinstance(member, EnsembleLayerNorm):
                    member.weight.copy_(torch.stack([net[i].weight for net in mlps]).unsqueeze(1))  # (E,1,H)
                    member.bias.copy_(torch.stack([net[i].bias for net in mlps]).unsqueeze(1))  # (E,1,H)
        return ens

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        h = x.reshape(1, -1, x.shape[-1]).expand(self.num, -1, -1)  # (..., in) -> (E, N, in)
        h = super().forward(h)  # (E, N, out)
        return h.reshape(self.num, *lead, h.shape[-1])  # (E, ..., out)
