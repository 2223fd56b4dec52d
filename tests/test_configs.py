"""Every JSON file in configs/ parses into the config class of the command that reads it (lerobot-train,
flowmpc-train-online, flowmpc-eval), the way that command parses ``--config_path``; paper values asserted."""

import json
import shutil
import sys
from pathlib import Path

import pytest

from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from lerobot_flowmpc import compat
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.eval.config import normalize_argv, parse_eval_cli
from lerobot_flowmpc.online.config import OnlineTrainConfig
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
FILES = sorted(p.name for p in CONFIGS.glob("*.json"))
TRAIN = [n for n in FILES if n.startswith(("fm_", "flowmpc_"))]
ONLINE = [n for n in FILES if n.startswith("online_")]
EVAL = [n for n in FILES if n.startswith("eval_")]
# The paper's settings ("Implementation Choices"): task, world model, H, hidden dim; both K=512, K_pi=24.
PAPER = {
    "pickcube": ("PickCube-v1", "state", 1, 512),
    "picksingleycb": ("PickSingleYCB-v1", "latent", 3, 384),
}


def paper_setting(name: str) -> tuple | None:
    return next((v for k, v in PAPER.items() if name.endswith(f"_{k}_paper.json")), None)


@pytest.fixture(autouse=True)
def fresh_parser_state(monkeypatch, tmp_path):
    """lerobot's parser keeps `policy.path` values read from config files in module globals; isolate them.
    Relative output dirs in the files resolve under tmp_path (a real run would refuse existing ones)."""
    monkeypatch.chdir(tmp_path)
    with compat.fresh_parser_state():
        yield


def check_flowmpc_paper(pol, name: str) -> None:
    _, world_model, horizon, hidden = paper_setting(name)
    assert isinstance(pol, FlowMPCConfig)
    assert (pol.world_model, pol.horizon, pol.hidden_dim, pol.num_layers) == (world_model, horizon, hidden, 2)
    assert (pol.num_samples, pol.num_fm_samples, pol.mode) == (512, 24, "flowmpc")
    assert isinstance(pol.get_scheduler_preset(), CosineDecayWithWarmupSchedulerConfig)


def test_every_config_file_is_tested():
    assert FILES and sorted(TRAIN + ONLINE + EVAL) == FILES
    for name in FILES:
        json.loads((CONFIGS / name).read_text())
    assert {n for n in FILES if paper_setting(n)} >= {
        f"{kind}_{task}_paper.json" for kind in ("fm", "flowmpc", "online", "eval") for task in PAPER
    }


@pytest.mark.parametrize("name", TRAIN)
def test_lerobot_train_config(name, monkeypatch):
    path = str(CONFIGS / name)
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={path}"])
    cfg = TrainPipelineConfig.from_pretrained(path, cli_args=[])  # what lerobot-train does with the file
    cfg.validate()
    assert cfg.dataset.repo_id.startswith("local/") and cfg.dataset.root
    assert cfg.output_dir is not None and not Path(cfg.output_dir).is_absolute()
    assert cfg.policy.push_to_hub is False
    if name.startswith("fm_"):
        assert isinstance(cfg.policy, FlowMatchingConfig)
        if name.endswith("_cpu.json"):
            assert cfg.policy.device == "cpu"
        return
    assert isinstance(cfg.policy, FlowMPCConfig) and cfg.policy.fm_policy_path is None  # given at run time
    assert isinstance(cfg.scheduler, CosineDecayWithWarmupSchedulerConfig)  # the paper's cosine schedule
    if paper_setting(name):
        check_flowmpc_paper(cfg.policy, name)
    else:
        assert cfg.policy.device == "cpu"
        assert cfg.policy.hidden_dim < 512 and cfg.policy.num_samples < 512


@parser.wrap()
def _parse_online(cfg: OnlineTrainConfig) -> OnlineTrainConfig:
    return cfg


def parse_online(monkeypatch, path: Path, *flags: str) -> OnlineTrainConfig:
    """Parse exactly as ``flowmpc-train-online --config_path=<path> <flags>`` does."""
    monkeypatch.setattr(sys, "argv", ["flowmpc-train-online", f"--config_path={path}", *flags])
    return _parse_online()


def tiny_flowmpc_checkpoint(where: Path, fm_dir: Path) -> None:
    cfg = FlowMPCConfig(fm_policy_path=str(fm_dir), hidden_dim=16, num_q=2, num_samples=256, device="cpu",
                        push_to_hub=False)
    cfg.save_pretrained(where)


@pytest.mark.parametrize("name", ONLINE)
def test_online_config(name, monkeypatch, tmp_path, fm_checkpoint):
    path = CONFIGS / name
    data = json.loads(path.read_text())
    setting = paper_setting(name)
    if "path" in data["policy"]:  # continues from a checkpoint: make one where the file points
        state_dim = ManiSkillEnvConfig(obs_mode="state").agent_pos_dim
        tiny_flowmpc_checkpoint(Path(data["policy"]["path"]), fm_checkpoint(state_dim=state_dim))
    cfg = parse_online(monkeypatch, path)
    assert isinstance(cfg.env, ManiSkillEnvConfig) and cfg.env.reward_mode == "sparse"
    assert cfg.env.episode_length == 50 and cfg.dataset.root and cfg.output_dir
    assert isinstance(cfg.policy, FlowMPCConfig)
    if setting:
        assert cfg.env.task == setting[0] and cfg.env.obs_mode == "rgb"
        check_flowmpc_paper(cfg.policy, name)
        assert cfg.use_lr_schedule  # cosine over the online updates
        assert cfg.policy.fm_policy_path is None
        # the documented command adds the FM checkpoint; the file's paper values stay
        fm_dir = fm_checkpoint(state_dim=7, with_camera=True)
        cfg = parse_online(monkeypatch, path, f"--policy.fm_policy_path={fm_dir}", "--online_steps=10")
        check_flowmpc_paper(cfg.policy, name)
        assert cfg.policy.fm_config["type"] == "flow_matching" and cfg.online_steps == 10
    else:
        assert cfg.env.sim_backend == "cpu" and cfg.policy.device == "cpu"
        assert Path(cfg.policy.pretrained_path) == Path(data["policy"]["path"])
        assert cfg.policy.num_samples == 256  # from the checkpoint
        # policy fields beside "path" in the file, then --policy.* flags, override the checkpoint's config
        data["policy"]["num_samples"] = 64
        data["policy"]["iterations"] = 2
        edited = tmp_path / "edited.json"
        edited.write_text(json.dumps(data))
        cfg = parse_online(monkeypatch, edited, "--policy.iterations=3")
        assert (cfg.policy.num_samples, cfg.policy.iterations) == (64, 3)


@pytest.mark.parametrize("name", EVAL)
def test_eval_config(name):
    data = json.loads((CONFIGS / name).read_text())
    cfg = parse_eval_cli([f"--config_path={CONFIGS / name}"])
    assert isinstance(cfg.env, ManiSkillEnvConfig) and cfg.env.episode_length == 50
    assert cfg.policy.path == data["policy"]["path"] and len(cfg.policy.path) == 2
    assert cfg.label == ["FM", "FlowMPC"]
    keys = ("n_episodes", "batch_size", "seed")
    assert [getattr(cfg, k) for k in keys] == [data[k] for k in keys]
    assert str(cfg.output_dir) == data["output_dir"] and cfg.policy.overrides == []
    setting = paper_setting(name)
    if setting:
        assert cfg.env.task == setting[0] and cfg.env.obs_mode == "rgb"
        assert cfg.n_episodes == 4096  # the paper's evaluation size
    else:
        assert cfg.env.sim_backend == "cpu"


def test_eval_config_path_overrides_and_errors(tmp_path, capsys):
    path = CONFIGS / "eval_pickcube_cpu.json"
    cfg = parse_eval_cli([
        f"--config_path={path}", "--policy.path=a/pretrained_model", "--label=A", "--n_episodes=5",
        "--env.camera_width=64", "--policy.num_samples=32",
    ])
    assert cfg.policy.path == ["a/pretrained_model"] and cfg.label == ["A"]  # the command line's lists win
    assert cfg.n_episodes == 5 and cfg.batch_size == 10  # flags win, the rest comes from the file
    assert cfg.env.camera_width == 64 and cfg.env.obs_mode == "state"
    assert cfg.policy.overrides == ["--num_samples=32"]

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"n_episode": 3}))
    with pytest.raises(SystemExit, match=r"^error: .*n_episode") as err:
        parse_eval_cli([f"--config_path={bad}"])
    assert "\n" not in str(err.value.code)
    bad.write_text(json.dumps({"policy": {"path": ["x", "y"]}, "label": ["a"]}))
    with pytest.raises(SystemExit) as err:
        parse_eval_cli([f"--config_path={bad}"])
    assert err.value.code == 1 and capsys.readouterr().err == (
        "error: EvalConfig: got 1 --label for 2 --policy.path: give one per path or none\n")
    with pytest.raises(SystemExit, match="^error: --config_path=.*missing.json is not a file$"):
        parse_eval_cli([f"--config_path={tmp_path / 'missing.json'}"])
    shutil.copy(path, tmp_path / "copy.json")
    copy = str(tmp_path / "copy.json")
    cfg = parse_eval_cli(["--config_path", copy, "--label=x", "--policy.path=p"])
    assert (cfg.policy.path, cfg.label) == (["p"], ["x"])


def test_eval_list_flags_repeated_comma_or_bracketed():
    argv = ["--policy.path=a", "--label=A", "--policy.path=b", "--label=B", "--modes=flowmpc,mppi",
            "--train_dir=[t1,t2]", "--policy.mode=rerank", "--env.task=PickCube-v1", "--n_episodes=3"]
    assert normalize_argv(argv) == (
        ["--env.task=PickCube-v1", "--n_episodes=3", "--policy.path=[a,b]",
         "--label=[A,B]", "--modes=[flowmpc,mppi]", "--train_dir=[t1,t2]"],
        ["--mode=rerank"],
    )
    cfg = parse_eval_cli(argv)
    assert (cfg.policy.path, cfg.label, cfg.modes, cfg.train_dir) == (
        ["a", "b"], ["A", "B"], ["flowmpc", "mppi"], ["t1", "t2"])
    assert cfg.policy.overrides == ["--mode=rerank"] and cfg.n_episodes == 3
    assert parse_eval_cli([]).policy.path == []  # nothing given: the defaults


@pytest.mark.parametrize("argv, message", [
    (["--n_episodes=0"], "error: EvalConfig: n_episodes=0: must be >= 1; fix --n_episodes"),
    (["--modes=flowmpc,planner"], "error: EvalConfig: unknown planner mode(s) ['planner'] in --modes: choose "
     "from ('flowmpc', 'mppi', 'fm_only', 'rerank')"),
])
def test_eval_config_refuses_bad_values_in_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        parse_eval_cli(argv)
    assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [message]


def test_online_config_path_errors(tmp_path):
    from lerobot_flowmpc.online.config import check_config_path

    with pytest.raises(SystemExit, match="cannot read --config_path=.*missing.json"):
        check_config_path(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit, match="cannot read --config_path=.*bad.json"):
        check_config_path(str(bad))
    check_config_path(str(CONFIGS / "online_pickcube_cpu.json"))  # a good file passes
