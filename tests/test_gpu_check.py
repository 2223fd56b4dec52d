"""benchmarks/gpu_check.py in its --tiny=true CPU form: the JSON and markdown it writes, their arithmetic,
and its options."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", _PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules["gpu_check"]


def test_tiny_check_writes_json_and_table(gpu_check, tmp_path):
    out = tmp_path / "check"
    result = gpu_check.main([f"--output_dir={out}", "--tiny=true", "--device=cpu", "--torch_threads=1"])
    assert json.loads((out / "gpu_check.json").read_text()) == json.loads(json.dumps(result))
    rows = result["planning"]
    assert [(r["envs"], r["world_model"], r["H"]) for r in rows] == [
        (1, "state", 1), (1, "latent", 3), (2, "state", 1), (2, "latent", 3)]
    for r in rows:
        assert r["step_ms"] == pytest.approx(r["encode_ms"] + r["fm_proposals_ms"] + r["plan_ms"], rel=1e-12)
        assert r["env_steps_per_s"] == pytest.approx(1e3 * r["envs"] / r["step_ms"], rel=1e-12)
    tr = result["fm_training"]
    assert tr["samples_per_s"] == pytest.approx(tr["batch"] * tr["updates_per_s"], rel=1e-12)
    table = (out / "gpu_check.md").read_text().splitlines()
    assert table[-4:] == [
        f"| {r['envs']} | {r['world_model']} | {r['H']} | {r['encode_ms']:.2f} | "
        f"{r['fm_proposals_ms']:.2f} | "
        f"{r['plan_ms']:.2f} | {r['step_ms']:.2f} | {r['env_steps_per_s']:.1f} |" for r in rows
    ]
    with pytest.raises(SystemExit, match="exists and is not empty"):  # results already written stay
        gpu_check.main([f"--output_dir={out}", "--tiny=true", "--device=cpu"])


def test_options_parse_and_bad_values_are_refused_in_one_line(gpu_check, tmp_path, capsys):
    from lerobot_flowmpc.cli_config import parse_cli

    cfg = parse_cli(gpu_check.GpuCheckConfig, [f"--output_dir={tmp_path / 'o'}", "--tiny=true", "--reps=3"])
    assert (cfg.output_dir, cfg.tiny, cfg.reps, cfg.device, cfg.torch_threads) == (
        tmp_path / "o", True, 3, None, 0)
    for argv, message in [
        ([f"--output_dir={tmp_path / 'o'}", "--reps=0"],
         "error: GpuCheckConfig: reps=0: must be >= 1; fix --reps"),
        (["--tiny=true"], "error: GpuCheckConfig: no output folder: pass --output_dir=<new folder>"),
    ]:
        with pytest.raises(SystemExit) as err:
            gpu_check.main(argv)
        assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [message]
    assert not (tmp_path / "o").exists()  # refused before anything is made


def test_the_check_needs_no_simulator():
    """Only torch, LeRobot and this package: the module and what it imports never load mani_skill."""
    import subprocess

    code = ("import sys, runpy; sys.argv = ['gpu_check', '--help']\n"
            "try:\n    runpy.run_path(sys.argv_path)\nexcept SystemExit:\n    pass\n")
    code = code.replace("sys.argv_path", repr(str(_PATH)))
    code += "assert not [m for m in sys.modules if m.partition('.')[0] == 'mani_skill'], 'mani_skill'\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
