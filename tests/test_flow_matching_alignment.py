"""Closed-loop alignment of the flow_matching policy with its training samples (exact answers).

An oracle velocity field that knows the recorded episode returns, for the observation it is conditioned on,
the velocity whose Euler integral from t=1 lands exactly on the recorded (normalized) action chunk of that
frame. Driving ``select_action`` through the saved pre/post processors must then reproduce every recorded
action: this checks chunk start (current step), executed slice chunk[0 .. n_action_steps-1], the order of
the observation queue (frames t-1, t like the dataset's delta indices), the normalize -> unnormalize round
trip and the sign/time convention of the Euler integration together.
"""

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flow_matching.processor_flow_matching import (
    make_flow_matching_pre_post_processors,
)

torch.set_num_threads(1)
STATE, ACT = "observation.state", "action"
T, D_S, D_A = 23, 3, 4


def episode() -> tuple[torch.Tensor, torch.Tensor]:
    """Raw states (T, D_S) whose first coordinate is the frame index, raw actions (T, D_A) in odd ranges."""
    g = torch.Generator().manual_seed(0)
    steps = torch.arange(T, dtype=torch.float32)
    states = torch.stack([steps, torch.randn(T, generator=g), steps.sqrt()], dim=1)  # (T, D_S)
    actions = torch.rand(T, D_A, generator=g) * torch.tensor([2.0, 0.5, 4.0, 1.0]) - 0.3  # (T, D_A)
    return states, actions


def stats_of(x: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"min": x.min(0).values, "max": x.max(0).values, "mean": x.mean(0), "std": x.std(0)}


def min_max(x: torch.Tensor, s: dict[str, torch.Tensor]) -> torch.Tensor:
    return 2 * (x - s["min"]) / (s["max"] - s["min"]) - 1


@pytest.mark.parametrize(("n_obs_steps", "horizon", "n_action_steps"), [(2, 8, 4), (2, 16, 8), (1, 8, 3)])
def test_oracle_velocity_replays_recorded_actions_in_closed_loop(n_obs_steps, horizon, n_action_steps):
    states, actions = episode()
    stats = {STATE: stats_of(states), ACT: stats_of(actions)}
    cfg = FlowMatchingConfig(
        device="cpu", input_features={STATE: PolicyFeature(FeatureType.STATE, (D_S,))},
        output_features={ACT: PolicyFeature(FeatureType.ACTION, (D_A,))}, n_obs_steps=n_obs_steps,
        horizon=horizon, n_action_steps=n_action_steps, down_dims=(16, 32), time_embed_dim=16,
        num_inference_steps=5,
    )
    policy = FlowMatchingPolicy(cfg).eval()
    pre, post = make_flow_matching_pre_post_processors(cfg, stats)
    norm_states = min_max(states, stats[STATE])  # (T, D_S), what training conditions on
    norm_actions = min_max(actions, stats[ACT])  # (T, D_A), what training regresses
    replans: list[int] = []

    def oracle(x_t: torch.Tensor, t: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        frames = global_cond.reshape(-1, n_obs_steps, D_S)  # (B, n_obs, D_S), oldest first
        step = int(round(float((frames[0, -1, 0] + 1) / 2 * (T - 1))))  # current frame index
        # the training sample of frame `step`: observations at delta indices -(n_obs-1)..0 (first frame
        # repeated at the episode start), actions at 0..horizon-1 (last action repeated past the end)
        obs_idx = [max(step + d, 0) for d in cfg.observation_delta_indices]
        act_idx = [min(step + d, T - 1) for d in cfg.action_delta_indices]
        torch.testing.assert_close(frames[0], norm_states[obs_idx], rtol=0, atol=1e-6)
        if not replans or replans[-1] != step:
            replans.append(step)
        target = norm_actions[act_idx].expand_as(x_t)  # (B, horizon, D_A)
        return (x_t - target) / t[:, None, None]  # straight line from x_t to the target, reached at t=0

    policy.velocity = oracle
    executed = []
    for k in range(T):
        batch = pre({STATE: states[k : k + 1]})  # (1, D_S) like the env's batched observation
        executed.append(post(policy.select_action(batch))[0])  # (D_A,)
    torch.testing.assert_close(torch.stack(executed), actions, rtol=0, atol=1e-5)
    assert replans == list(range(0, T, n_action_steps))
