"""Bad input on the data side ends in one error naming the file / episode / option and the fix, raised
before anything is written, and leaves nothing on disk: corrupt trajectory files, option values that would
drop or write no episodes, non-finite collected episodes, stale temporary folders of killed runs, truncated
checkpoint files on resume and a missing dataset folder."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from conftest import assert_nothing_left

from lerobot_flowmpc.datasets.cli import collect_main, convert_main
from lerobot_flowmpc.datasets.convert import ConversionError, convert_maniskill

TASK = "PickCube-v1"


def _record(out_dir: Path, episodes: int, steps: int) -> Path:
    """A state-only sparse-reward ManiSkill trajectory of uniform random actions (no episode succeeds)."""
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = gym.make(TASK, obs_mode="state", control_mode="pd_ee_delta_pos", reward_mode="sparse",
                   sim_backend="physx_cpu", render_backend="cpu", max_episode_steps=steps)
    env = RecordEpisode(env, output_dir=str(out_dir), trajectory_name="traj", save_video=False)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        env.reset(seed=200 + ep)
        for _ in range(steps):
            env.step(torch.from_numpy(rng.uniform(-1, 1, (1, 4)).astype(np.float32)))
    env.close()
    return out_dir / "traj.h5"


@pytest.fixture(scope="module")
def traj_file(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("traj"), episodes=3, steps=6)


def _copy(src: Path, dst_dir: Path) -> Path:
    dst_dir.mkdir(parents=True)
    shutil.copy(src, dst_dir / src.name)
    shutil.copy(src.with_suffix(".json"), dst_dir / src.with_suffix(".json").name)
    return dst_dir / src.name


def _cli_error(main, argv: list[str]) -> str:
    """The one line a dataset script exits with."""
    with pytest.raises(SystemExit) as err:
        main(argv)
    msg = str(err.value.code)
    assert msg.startswith("error: ") and "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------------------------------------ convert
def test_convert_overwritten_bytes_stop_naming_file_and_episode(traj_file, tmp_path):
    """Data bytes of traj_1/actions overwritten (NaN, 1e35) used to convert with exit 0."""
    h5 = _copy(traj_file, tmp_path / "in")
    with h5py.File(h5) as f:
        offset = f["traj_1/actions"].id.get_offset()  # contiguous storage
    data = bytearray(h5.read_bytes())
    data[offset : offset + 16] = b"\xff" * 8 + np.float32(1e35).tobytes() * 2
    h5.write_bytes(bytes(data))
    msg = _cli_error(convert_main, [f"--traj_path={h5}", f"--dataset.root={tmp_path / 'ds'}"])
    assert msg == (
        f"error: {h5}: traj_1/actions has non-finite values (NaN/inf), first at step 0; the file is corrupt "
        "(data overwritten?): re-record it, or remove traj_1 from the episodes of traj.json to convert the "
        "others."
    )
    assert_nothing_left(tmp_path, "ds")


@pytest.mark.parametrize(
    ("path", "index", "value", "message"),
    [
        ("traj_2/obs", (3, 5), np.inf, "traj_2/obs has non-finite values (NaN/inf), first at step 3"),
        ("traj_0/rewards", (4,), np.nan, "traj_0/rewards has non-finite values (NaN/inf), first at step 4"),
        ("traj_1/actions", (2, 3), 1.5, "traj_1/actions[2, 3] = 1.5 is outside the bounds [-1, 1] of "
         "control_mode='pd_ee_delta_pos'"),
        ("traj_1/actions", (5, 0), -1e35, "traj_1/actions[5, 0] = -1.0000000409184788e+35 is outside the "
         "bounds [-1, 1] of control_mode='pd_ee_delta_pos'"),
    ],
)
def test_convert_bad_values_stop_before_writing(
    traj_file, tmp_path, monkeypatch, path, index, value, message
):
    h5 = _copy(traj_file, tmp_path / "in")
    with h5py.File(h5, "a") as f:
        f[path][index] = value
    episode = path.split("/")[0]
    from lerobot_flowmpc.datasets import convert as convert_mod

    def never(*a, **kw):
        raise AssertionError("the dataset was created before the check")

    monkeypatch.setattr(convert_mod, "create_dataset", never)
    with pytest.raises(ConversionError) as err:
        convert_maniskill(h5, tmp_path / "ds", progress=False)
    assert str(err.value) == (
        f"{h5}: {message}; the file is corrupt (data overwritten?): re-record it, or remove {episode} from "
        "the episodes of traj.json to convert the others."
    )
    assert_nothing_left(tmp_path, "ds")


@pytest.mark.parametrize("n", [0, -1])
def test_convert_max_episodes_must_be_positive(traj_file, tmp_path, n):
    msg = _cli_error(convert_main, [f"--traj_path={traj_file}", f"--dataset.root={tmp_path / 'ds'}",
                                    f"--n_episodes={n}"])
    assert msg == f"error: --n_episodes must be >= 1 (or null: all), got {n}"
    with pytest.raises(ConversionError) as err:  # the library says it too, for callers in Python
        convert_maniskill(traj_file, tmp_path / "ds", max_episodes=n, progress=False)
    assert str(err.value) == (
        f"max_episodes must be >= 1, got {n}: pass a positive --n_episodes, or leave it out to convert every "
        "episode."
    )
    assert_nothing_left(tmp_path, "ds")


def test_convert_writing_no_episode_stops_with_the_fix(traj_file, tmp_path):
    msg = _cli_error(convert_main, [f"--traj_path={traj_file}", f"--dataset.root={tmp_path / 'ds'}",
                                    "--only_successful=true"])
    assert msg == (
        f"error: No episode of {traj_file} to convert: none of its 3 episodes is successful at the end "
        "(only_successful=True); drop --only_successful, or record more or better demos."
    )
    assert_nothing_left(tmp_path, "ds")
    h5 = _copy(traj_file, tmp_path / "empty")
    json_path = h5.with_suffix(".json")
    meta = json.loads(json_path.read_text())
    json_path.write_text(json.dumps({**meta, "episodes": []}))
    with pytest.raises(ConversionError) as err:
        convert_maniskill(h5, tmp_path / "ds", progress=False)
    assert str(err.value) == (
        f"No episode to convert: {json_path} lists none; pass a trajectory recorded with at least one "
        "episode."
    )
    assert_nothing_left(tmp_path, "ds")


# ------------------------------------------------------------------------------------------------ collect
class _DivergingExpert:
    """The scripted expert, whose actions turn NaN from step 2 of its second episode."""

    def __init__(self, env_cfg):
        from lerobot_flowmpc.experts.scripted import ScriptedPickExpert

        self.inner = ScriptedPickExpert(task=env_cfg.task, control_mode=env_cfg.control_mode)
        self.episode, self.t = -1, 0

    def reset(self) -> None:
        self.inner.reset()
        self.episode, self.t = self.episode + 1, 0

    def act(self, environment_state: np.ndarray) -> np.ndarray:
        action = self.inner.act(environment_state)
        self.t += 1
        return np.full_like(action, np.nan) if self.episode == 1 and self.t > 2 else action


def test_collect_non_finite_episode_stops_naming_index_and_seed(tmp_path, monkeypatch):
    from lerobot_flowmpc.datasets import collect as collect_mod

    monkeypatch.setattr(collect_mod, "make_expert", lambda kind, cfg, path=None: _DivergingExpert(cfg))
    msg = _cli_error(collect_main, [f"--dataset.root={tmp_path / 'ds'}", "--env.obs_mode=state",
                                    "--env.episode_length=4", "--n_episodes=3", "--seed=7"])
    assert msg == (
        "error: collected episode 1 (seed 8) has non-finite values (NaN/inf) in action at step 2; nothing "
        "was written: the expert or the simulation diverged, check the expert (--expert_path) and the env "
        "settings, or start from another --seed."
    )
    assert_nothing_left(tmp_path, "ds")


def test_collect_no_episode_to_write_is_one_line(tmp_path):
    root = f"--dataset.root={tmp_path / 'ds'}"
    msg = _cli_error(collect_main, [root, "--env.obs_mode=state", "--n_episodes=0"])
    assert msg == "error: --n_episodes must be >= 1, got 0"
    msg = _cli_error(collect_main, [root, "--env.obs_mode=state", "--n_episodes=3", "--max_attempts=2"])
    assert msg == (
        "error: max_attempts (2) must be >= num_episodes (3): raise --max_attempts or lower --n_episodes."
    )
    assert list(tmp_path.iterdir()) == []


class _BlowUpEnv:
    """An env whose observation turns NaN after its third step, and rewards of 0."""

    action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    def reset(self, seed=None):
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        value = np.nan if self.t >= 3 else 0.0
        return {"agent_pos": np.full(9, value, np.float32), "environment_state": np.zeros(42, np.float32)}

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, False, self.t >= 5, {"is_success": False}


def test_rollout_stops_at_the_first_non_finite_observation():
    from lerobot_flowmpc.datasets.collect import NonFiniteEpisodeError, rollout_episode

    class Expert:
        def reset(self):
            pass

        def act(self, state):
            return np.zeros((1, 4), np.float32)

    with pytest.raises(NonFiniteEpisodeError) as err:
        rollout_episode(_BlowUpEnv(), Expert(), seed=0, store_env_state=False, cameras=(), task="t")
    assert (err.value.key, err.value.step) == ("observation.state", 3)
    assert str(err.value) == "non-finite values (NaN/inf) in observation.state at step 3"


# ------------------------------------------------------------------------------------------ stale temps
_WRITER = """
import sys, time
from lerobot_flowmpc.atomic import atomic_dir, atomic_file
final = sys.argv[1]
with (atomic_dir(final) if sys.argv[2] == "dir" else atomic_file(final)) as tmp:
    (tmp / "half.txt" if sys.argv[2] == "dir" else tmp).write_text("half")
    print("ready", flush=True)
    time.sleep(600)
"""


def _writer(final: Path, kind: str):
    """A subprocess inside an atomic write of `final`, blocked once it has written to its temporary path."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(final), kind], stdout=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout.readline() == "ready\n"
    return proc


def _temps(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}.tmp-"))


def _dead_pid() -> int:
    """The pid of a process that has exited."""
    cmd = [sys.executable, "-c", "import os; print(os.getpid())"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return int(proc.stdout)


def test_the_next_write_removes_what_a_killed_writer_left(tmp_path):
    from lerobot_flowmpc.atomic import atomic_dir, atomic_file

    for kind, final in (("dir", tmp_path / "ds"), ("file", tmp_path / "replay.npz")):
        proc = _writer(final, kind)
        proc.kill()
        proc.wait()
        [left] = _temps(tmp_path, final.name)  # SIGKILL: nothing cleaned up
        assert left.startswith(f".{final.name}.tmp-") and f"-{proc.pid}-" in left
        with (atomic_dir(final) if kind == "dir" else atomic_file(final)) as tmp:
            (tmp / "a.txt" if kind == "dir" else tmp).write_text("new")
        assert _temps(tmp_path, final.name) == []
        assert (final / "a.txt" if kind == "dir" else final).read_text() == "new"


def test_live_writers_and_other_final_paths_keep_their_temps(tmp_path):
    from lerobot_flowmpc import atomic
    from lerobot_flowmpc.atomic import atomic_dir

    live = _writer(tmp_path / "a", "dir")  # a concurrent writer of the same final path, alive
    try:
        [live_temp] = _temps(tmp_path, "a")
        assert live_temp.startswith(f".a.tmp-{atomic._HOST}-{live.pid}-")
        dead = _dead_pid()
        other_final = tmp_path / f".b.tmp-{atomic._HOST}-{dead}-x1"  # a dead writer of another final path
        other_host = tmp_path / f".a.tmp-0badc0de-{dead}-x2"  # a writer on another machine (shared folder)
        for p in (other_final, other_host):
            p.mkdir()
        with atomic_dir(tmp_path / "a", replace=True) as tmp:
            (tmp / "mine.txt").write_text("1")
        assert _temps(tmp_path, "a") == sorted([live_temp, other_host.name])
        assert (tmp_path / live_temp / "a" / "half.txt").read_text() == "half"
        assert other_final.is_dir() and (tmp_path / "a" / "mine.txt").read_text() == "1"
    finally:
        live.kill()
        live.wait()


def test_a_swap_killed_midway_gets_the_old_folder_back(tmp_path):
    from lerobot_flowmpc import atomic
    from lerobot_flowmpc.atomic import remove_stale_temps

    holder = tmp_path / f".out.tmp-{atomic._HOST}-{_dead_pid()}-abc"
    (holder / "out.old").mkdir(parents=True)  # the old folder moved aside, the new one not yet in place
    (holder / "out.old" / "a.txt").write_text("old")
    (holder / "out").mkdir()
    own = tmp_path / f".out.tmp-{atomic._HOST}-{os.getpid()}-def"  # an earlier process, same pid
    own.mkdir()
    assert sorted(p.name for p in remove_stale_temps(tmp_path / "out")) == sorted([holder.name, own.name])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (tmp_path / "out" / "a.txt").read_text() == "old"


# ------------------------------------------------------------------------------------------------ online
EPISODE_LENGTH = 8


def _online_args(ds, fm, out: Path) -> list[str]:
    return [
        f"--dataset.repo_id={ds.repo_id}", f"--dataset.root={ds.root}",
        "--policy.type=flowmpc", "--policy.hidden_dim=32", "--policy.num_q=2", "--policy.num_samples=16",
        "--policy.num_fm_samples=4", "--policy.iterations=1", "--policy.num_elites=4", "--policy.device=cpu",
        "--policy.push_to_hub=false", f"--policy.fm_policy_path={fm}",
        "--env.type=maniskill", "--env.obs_mode=state", f"--env.episode_length={EPISODE_LENGTH}",
        "--env.sim_backend=cpu", "--env.render=false",
        "--batch_size=8", f"--save_freq={EPISODE_LENGTH}", "--eval_freq=-1", f"--output_dir={out}",
    ]


def _online_cfg(args: list[str]):
    import draccus

    from lerobot_flowmpc.online.config import OnlineTrainConfig

    return draccus.parse(OnlineTrainConfig, args=args)


@pytest.fixture(scope="module")
def online_run(tmp_path_factory, tiny_dataset, fm_checkpoint):
    """A finished run of two checkpoints (000008, 000016; last -> 000016) and the arguments that made it."""
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
    from lerobot_flowmpc.online.train_online import train_online

    env = ManiSkillEnvConfig(obs_mode="state", episode_length=EPISODE_LENGTH, sim_backend="cpu")
    ds = tiny_dataset(env=env, n_episodes=2, episode_len=EPISODE_LENGTH, repo_id="local/online_tiny")
    fm = fm_checkpoint(dataset=ds)
    out = tmp_path_factory.mktemp("online") / "run"
    args = _online_args(ds, fm, out)
    train_online(_online_cfg([*args, f"--online_steps={2 * EPISODE_LENGTH}"]))
    assert (out / "checkpoints" / "last").resolve().name == "000016"
    return {"out": out, "args": args, "ds": ds, "fm": fm}


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every path under `root` with its bytes (files) or target (links)."""
    return {str(p.relative_to(root)): os.readlink(p) if p.is_symlink() else p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_symlink() or p.is_file()}


def _damaged_run(online_run, tmp_path: Path, rel: str, damage) -> tuple[Path, Path]:
    """A copy of the run whose last checkpoint's file `rel` is damaged by `damage(path)`."""
    out = tmp_path / "run"
    shutil.copytree(online_run["out"], out, symlinks=True)
    ckpt = out / "checkpoints" / "000016"
    damage(ckpt / rel)
    return out, ckpt


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_a_replay_byte(path: Path) -> None:
    import zipfile

    with zipfile.ZipFile(path) as z:
        end_of_col0 = z.getinfo("col1.npy").header_offset - 1  # last data byte of col0.npy (stored)
    data = bytearray(path.read_bytes())
    data[end_of_col0] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("rel", "damage", "problem"),
    [
        ("pretrained_model/model.safetensors", _truncate, r"truncated or corrupt \(.+\)"),
        ("training_state/replay.npz", _truncate, r"truncated or corrupt \(File is not a zip file\)"),
        ("training_state/optimizer_state.safetensors", _truncate, r"truncated or corrupt \(.+\)"),
        ("training_state/online_state.json", _truncate, r"truncated or corrupt \(.+\)"),
        ("training_state/online_generators.safetensors", Path.unlink, "missing"),
        ("training_state/replay.npz", _flip_a_replay_byte,
         r"truncated or corrupt \(Bad CRC-32 for file 'col0\.npy'\)"),
    ],
)
def test_resume_from_a_damaged_checkpoint_names_the_file_and_the_way_back(online_run, tmp_path, rel, damage,
                                                                          problem):
    import re

    from lerobot_flowmpc.online.train_online import train_online

    out, ckpt = _damaged_run(online_run, tmp_path, rel, damage)
    before = _tree(out)
    args = [a if not a.startswith("--output_dir") else f"--output_dir={out}" for a in online_run["args"]]
    with pytest.raises(SystemExit) as err:
        train_online(_online_cfg([*args, "--resume=true", f"--online_steps={3 * EPISODE_LENGTH}"]))
    last = out / "checkpoints" / "last"
    msg = str(err.value.code)
    want = (re.escape(f"checkpoint file {ckpt / rel} is ") + problem
            + re.escape(f": delete {ckpt} and point {last} at the previous checkpoint "
                        f"(ln -sfn 000008 {last}), or start a new --output_dir"))
    assert re.fullmatch(want, msg), msg
    assert _tree(out) == before  # nothing written, nothing lost


def test_resume_without_an_earlier_checkpoint_says_so(online_run, tmp_path):
    from lerobot_flowmpc.online.checkpoint import check_checkpoint_files

    out, ckpt = _damaged_run(online_run, tmp_path, "pretrained_model/model.safetensors", Path.unlink)
    shutil.rmtree(out / "checkpoints" / "000008")
    with pytest.raises(SystemExit) as err:
        check_checkpoint_files(out / "checkpoints" / "last")
    assert str(err.value.code) == (
        f"checkpoint file {ckpt}/pretrained_model/model.safetensors is missing: delete {ckpt} (there is no "
        "earlier checkpoint), or start a new --output_dir"
    )


def test_a_missing_dataset_root_is_named(online_run, tmp_path):
    from lerobot_flowmpc.online.train_online import train_online

    hint = ("pass the folder of a LeRobotDataset (written by flowmpc-collect or flowmpc-convert), or leave "
            "--dataset.root out to download --dataset.repo_id from the Hub")
    out = tmp_path / "run"
    for root, problem in ((tmp_path / "nope", "does not exist"),
                          (tmp_path, "holds no LeRobotDataset (no meta/info.json)")):
        args = [f"--dataset.root={root}" if a.startswith("--dataset.root") else
                f"--output_dir={out}" if a.startswith("--output_dir") else a for a in online_run["args"]]
        with pytest.raises(SystemExit) as err:
            train_online(_online_cfg([*args, f"--online_steps={EPISODE_LENGTH}"]))
        assert str(err.value.code) == f"--dataset.root={root} {problem}: {hint}"
        assert not out.exists()


def test_a_sound_checkpoint_passes_the_check(online_run):
    from lerobot_flowmpc.online.checkpoint import check_checkpoint_files

    check_checkpoint_files(online_run["out"] / "checkpoints" / "last")
    check_checkpoint_files(online_run["out"] / "checkpoints" / "000008")


def test_online_training_of_a_non_flowmpc_checkpoint_names_the_fix(online_run, tmp_path):
    from lerobot_flowmpc.online.train_online import train_online

    fm = Path(__file__).parent / "artifacts" / "flow_matching"
    out = tmp_path / "run"
    args = [f"--output_dir={out}" if a.startswith("--output_dir") else a
            for a in online_run["args"] if not a.startswith("--policy.")]
    from lerobot.configs.policies import PreTrainedConfig

    cfg = _online_cfg([*args, f"--online_steps={EPISODE_LENGTH}"])
    cfg.policy = PreTrainedConfig.from_pretrained(fm)  # what --policy.path=<the FM checkpoint> resolves to
    with pytest.raises(SystemExit) as err:
        train_online(cfg)
    assert str(err.value.code) == (
        "--policy is a 'flow_matching' policy, but online training trains a FlowMPC world model: pass "
        "--policy.path=<flowmpc checkpoint>, or --policy.type=flowmpc --policy.fm_policy_path=<this "
        "flow_matching checkpoint>"
    )
