"""benchmarks/fit_q_to_returns.py: discounted returns by hand, the Q heads refitted to planted returns
(held-out error falls, nothing but the Q heads and their targets moves, targets equal the heads), the
checkpoint it writes, and its one-line refusals."""

import numpy as np
import pytest
import torch
from conftest import load_benchmark, save_flowmpc_checkpoint

from lerobot_flowmpc.online.replay import ReplayBuffer
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

D_S, A, T = 7, 4, 6
KEYS = ["observation.state", "action", "next.reward", "next.done", "next.success"]


def test_discounted_returns_restart_at_every_episode():
    fit = load_benchmark("fit_q_to_returns.py")
    reward = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 2.0])
    returns = fit.discounted_returns(reward, [(0, 3), (3, 5), (5, 6)], gamma=0.5)
    assert returns.tolist() == [0.25, 0.5, 1.0, 1.0, 0.0, 2.0]  # G_t = r_t + 0.5 G_{t+1}, 0 after the end
    assert returns.dtype == np.float32


def planted_replay(folder, seed: int = 0, episodes: int = 40, keys: tuple[str, ...] = tuple(KEYS),
                   d_s: int = D_S) -> ReplayBuffer:
    """10 demonstrations, then 30 online episodes; each repeats one random action, rewarded 1 at every frame
    where its first coordinate is positive, and the state's first entry is the time step: G_t is a function
    of (s_t, a_t). An episode ends in success where its last frame is rewarded."""
    rng = np.random.default_rng(seed)
    replay = ReplayBuffer(list(keys))
    for e in range(episodes):
        action = np.repeat(rng.uniform(-1, 1, (1, A)), T, 0).astype(np.float32)  # (T, A)
        state = rng.uniform(-1, 1, (T, d_s)).astype(np.float32)
        state[:, 0] = np.arange(T) / T
        reward = (action[:, 0] > 0).astype(np.float32)
        frames = {"observation.state": state, "action": action, "next.reward": reward,
                  "next.done": np.zeros(T, bool), "next.success": reward.astype(bool)}
        replay.add_episode({k: frames[k] for k in keys}, expert=e < 10)
    replay.save(folder)
    return replay


@pytest.mark.parametrize("world_model", ["state", "latent"])
def test_q_refitted_to_planted_returns(fm_checkpoint, tmp_path, capsys, world_model):
    fit = load_benchmark("fit_q_to_returns.py")
    _, ckpt = save_flowmpc_checkpoint(fm_checkpoint, D_S, tmp_path / "flowmpc", world_model=world_model)
    planted_replay(tmp_path / "replay")
    args = [f"--policy_path={ckpt}", f"--replay_dir={tmp_path / 'replay'}", "--steps=400", "--lr=3e-3",
            "--batch_size=64", "--held_out_every=4"]
    figures = fit.main([*args, f"--output_dir={tmp_path / 'refit'}"])
    printed = capsys.readouterr().out
    assert "240 frames in 40 episodes (10 demonstrations)" in printed and "10 episodes held out" in printed
    assert "8 online episodes scored" in printed  # episodes 11, 15, ..., 39
    assert figures["mse_held_out_after"] < 0.2 * figures["mse_held_out_before"]  # frames it never saw
    assert figures["auc_first_frame_after"] == 1.0  # Q_min at t = 0 orders the 8 held-out online episodes
    before, after = FlowMPCPolicy.from_pretrained(ckpt), FlowMPCPolicy.from_pretrained(tmp_path / "refit")
    old, new = before.state_dict(), after.state_dict()
    moved = {k for k in old if not torch.equal(old[k], new[k])}
    assert moved and all(k.startswith(("world_model._q.", "world_model._q_target.")) for k in moved)  # (a
    # latent model's target encoder too stays as it was)
    z, a = torch.randn(5, D_S), torch.rand(5, A) * 2 - 1
    wm = after.world_model
    assert torch.equal(wm.q(wm.encode(z), a, target=True), wm.q(wm.encode(z), a))  # targets synced
    assert {p.name for p in (tmp_path / "refit").iterdir()} == {p.name for p in ckpt.iterdir()} | {
        "returns_fit.json"}  # how it was fitted, beside every file of the checkpoint

    with pytest.raises(SystemExit, match="exists and is not empty"):  # before any fit; what is there is kept
        fit.main([*args, f"--output_dir={tmp_path / 'refit'}"])
    assert torch.equal(FlowMPCPolicy.from_pretrained(tmp_path / "refit").state_dict()[next(iter(moved))],
                       new[next(iter(moved))])
    with pytest.raises(SystemExit) as err:  # the default: the online run's training_state beside it
        fit.main([f"--policy_path={ckpt}"])
    assert str(err.value) == (f"no replay.npz in {tmp_path / 'training_state'}: pass --replay_dir=<the "
                              "online run's checkpoints/last/training_state>")
    with pytest.raises(SystemExit) as err:
        fit.main([f"--policy_path={ckpt}", "--steps=0"])
    assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [
        "error: FitQReturnsConfig: steps=0, lr=0.0003, batch_size=256, held_out_every=10: need steps >= 1, "
        "lr > 0, batch_size >= 1 and held_out_every >= 0; fix --steps / --lr / --batch_size / "
        "--held_out_every"]


def test_replays_it_cannot_fit_are_refused_in_one_line(fm_checkpoint, tmp_path, capsys):
    fit = load_benchmark("fit_q_to_returns.py")
    _, ckpt = save_flowmpc_checkpoint(fm_checkpoint, D_S, tmp_path / "flowmpc")
    cases = [
        ({"episodes": 10}, "holds no online episode, so no return of the planner's own: pass the replay of a "
         "flowmpc-train-online run"),
        ({"keys": tuple(KEYS[:-1])}, "lacks ['next.success']: pass the replay of a flowmpc-train-online "
         "run on a dataset recorded with next.success (flowmpc-collect records it)"),
        ({"d_s": D_S + 2}, f"the replay's state and FM latent have widths ({D_S + 2}, 0), the world model of "
         f"{ckpt} takes ({D_S}, 0): pass the replay of that checkpoint's run"),
    ]
    for i, (kw, message) in enumerate(cases):
        planted_replay(tmp_path / f"replay{i}", **kw)
        with pytest.raises(SystemExit) as err:
            fit.main([f"--policy_path={ckpt}", f"--replay_dir={tmp_path / f'replay{i}'}", "--steps=1",
                      f"--output_dir={tmp_path / 'never'}"])
        assert str(err.value).endswith(message), err.value
    assert not (tmp_path / "never").exists()  # nothing written
    with pytest.raises(SystemExit) as err:
        fit.main([f"--policy_path={ckpt}", "--held_out_every=1"])
    assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [
        "error: FitQReturnsConfig: held_out_every=1 holds every episode out of the fit: pass 0 (none) or 2 "
        "or more; fix --held_out_every"]
