"""`lerobot_flowmpc.compat`: the version check (inside / outside the supported ranges, exact messages, on
import) and every shim finding, in the installed libraries, what it reaches into."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import datasets
import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from lerobot.datasets import dataset_writer
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.processor import NormalizerProcessorStep

from lerobot_flowmpc import compat
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig

REPO = Path(__file__).resolve().parents[1]
SUPPORTED = {s.package: s for s in compat.SUPPORTED}
PIN = {
    "lerobot": "pip install 'lerobot>=0.6.1,<0.7'",
    "datasets": "pip install 'datasets>=4.0,<5'",
    "mani-skill": "pip install 'mani-skill==3.0.1'",
}


# ------------------------------------------------------------------------------------------------ versions
def test_installed_versions_are_supported():
    problems = {s.package: compat.version_problem(s, compat.installed_version(s.package))
                for s in compat.SUPPORTED}
    assert problems == {"lerobot": None, "datasets": None, "mani-skill": None}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an untested patch release would fail here
        assert compat.check_versions() is None


@pytest.mark.parametrize(
    ("package", "installed", "expected"),
    [
        ("lerobot", "0.6.1", None),
        ("lerobot", "0.6.4", None),
        ("lerobot", "0.6.0", "fatal"),
        ("lerobot", "0.7.0", "fatal"),
        ("lerobot", "1.0.0", "fatal"),
        ("datasets", "4.0.0", None),
        ("datasets", "4.8.5", None),
        ("datasets", "3.6.0", "fatal"),
        ("datasets", "5.0.0", "fatal"),
        ("mani-skill", "3.0.1", None),
        ("mani-skill", "3.0.2", "warning"),
        ("mani-skill", "3.0.0", "fatal"),
        ("mani-skill", "3.1.0", "fatal"),
        ("mani-skill", "not-a-version", "fatal"),
        ("mani-skill", None, None),  # optional: the policies and planner run without the simulator
    ],
)
def test_version_ranges(package, installed, expected):
    problem = compat.version_problem(SUPPORTED[package], installed)
    kind = None if problem is None else ("fatal" if problem[0] else "warning")
    assert kind == expected
    if problem is not None:  # one line that ends with the pin
        assert "\n" not in problem[1] and problem[1].endswith(PIN[package])


def test_version_messages():
    assert compat.version_problem(SUPPORTED["lerobot"], "0.7.0") == (
        True,
        "lerobot 0.7.0 is installed, but lerobot_flowmpc supports lerobot>=0.6.1,<0.7 (tested with 0.6.1); "
        "install a supported version: pip install 'lerobot>=0.6.1,<0.7'",
    )
    assert compat.version_problem(SUPPORTED["mani-skill"], "3.0.2") == (
        False,
        "mani-skill 3.0.2 is installed, but lerobot_flowmpc was tested with mani-skill 3.0.1 (supported: "
        "mani-skill==3.0.1); if something fails, pin the tested release: pip install 'mani-skill==3.0.1'",
    )
    assert compat.version_problem(SUPPORTED["datasets"], None) == (
        True,
        "datasets is not installed; lerobot_flowmpc needs datasets>=4.0,<5: pip install 'datasets>=4.0,<5'",
    )


def test_check_versions_raises_or_warns():
    real = {s.package: s.tested for s in compat.SUPPORTED}
    with pytest.raises(compat.UnsupportedVersionError) as err:
        compat.check_versions({**real, "datasets": "5.1.0"}.get)
    assert str(err.value) == (
        "datasets 5.1.0 is installed, but lerobot_flowmpc supports datasets>=4.0,<5 (tested with 4.8.5); "
        "install a supported version: pip install 'datasets>=4.0,<5'"
    )
    with pytest.warns(compat.UntestedVersionWarning) as record:
        compat.check_versions({**real, "mani-skill": "3.0.3"}.get)
    assert [str(w.message) for w in record] == [compat.version_problem(SUPPORTED["mani-skill"], "3.0.3")[1]]


def test_import_fails_with_one_line_on_an_unsupported_version():
    """Importing the package (as LeRobot's plugin discovery does) checks the versions before anything else."""
    code = (
        "import importlib.metadata as m\n"
        "real = m.version\n"
        "m.version = lambda name: '0.7.0' if name == 'lerobot' else real(name)\n"
        "import lerobot_flowmpc\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert out.returncode == 1
    assert out.stderr.strip().splitlines()[-1] == (
        "lerobot_flowmpc.compat.versions.UnsupportedVersionError: "
        + compat.version_problem(SUPPORTED["lerobot"], "0.7.0")[1]
    )


# --------------------------------------------------------------------------------------------------- shims
def test_every_shim_finds_its_target():
    assert compat.shim_problems() == []


def test_a_moved_target_is_reported(monkeypatch):
    version = compat.installed_version("lerobot")
    fix = "update lerobot_flowmpc/compat/ for this release or install a supported one (compat.SUPPORTED)"
    monkeypatch.delattr(dataset_writer, "embed_images")
    monkeypatch.setattr(LeRobotDataset, "_build_streaming_encoder",
                        staticmethod(lambda fps, rgb_encoder: None))
    assert compat.shim_problems() == [
        f"compat.episode_write_shortcuts: lerobot.datasets.dataset_writer.embed_images is gone in lerobot "
        f"{version}; {fix}",
        "compat.uses_streaming_encoder: LeRobotDataset._build_streaming_encoder takes "
        "('fps', 'rgb_encoder'), "
        "not ('fps', 'rgb_encoder', 'depth_encoder', 'encoder_queue_maxsize', 'encoder_threads') in lerobot "
        f"{version}; {fix}",
    ]


def test_episode_write_shortcuts_swap_and_restore():
    from datasets import arrow_dataset

    originals = (dataset_writer.embed_images, arrow_dataset.generate_fingerprint)
    table = {"a": [1, 2]}
    assert datasets.Dataset.from_dict(table)._fingerprint == datasets.Dataset.from_dict(table)._fingerprint
    with pytest.raises(KeyError), compat.episode_write_shortcuts():
        assert (dataset_writer.embed_images, arrow_dataset.generate_fingerprint) != originals
        a, b = datasets.Dataset.from_dict(table), datasets.Dataset.from_dict(table)
        assert a._fingerprint != b._fingerprint  # random, not a hash of the table
        assert dataset_writer.embed_images(a) is a  # no image feature: the same table, no map
        raise KeyError("swapped back on errors too")
    assert (dataset_writer.embed_images, arrow_dataset.generate_fingerprint) == originals


def test_uses_streaming_encoder_passes_lerobots_arguments():
    calls = []

    @compat.uses_streaming_encoder(lambda **kw: calls.append(kw) or "encoder")
    class Dataset(LeRobotDataset):
        pass

    assert Dataset._build_streaming_encoder(20, "rgb", "depth", 7, 1) == "encoder"
    assert calls == [{"fps": 20, "rgb_encoder": "rgb", "queue_maxsize": 7, "encoder_threads": 1}]
    assert LeRobotDataset._build_streaming_encoder is not Dataset._build_streaming_encoder


def test_normalizer_stats_with_and_without_stats():
    stats = {"observation.state": {"min": np.array([-1.0, 0.0]), "max": np.array([1.0, 2.0])}}
    step = NormalizerProcessorStep(
        features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,))},
        norm_map={FeatureType.STATE: NormalizationMode.MIN_MAX},
        stats=stats,
    )
    assert compat.normalizer_stats(step) == stats
    step.stats = None  # only the tensors: those, on the CPU
    got = compat.normalizer_stats(step)
    assert list(got) == ["observation.state"] and list(got["observation.state"]) == ["min", "max"]
    for name, value in stats["observation.state"].items():
        tensor = got["observation.state"][name]
        assert tensor.device == torch.device("cpu") and tensor.tolist() == value.tolist()


def test_policy_config_dict_round_trip():
    cfg = FlowMatchingConfig(
        device="cpu",
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
    )
    d = compat.policy_config_to_dict(cfg)
    assert d["type"] == "flow_matching"
    assert compat.policy_config_from_dict(d) == cfg
    assert compat.config_dict_features(d, "input_features") == cfg.input_features
    assert compat.config_dict_features(d, "output_features") == cfg.output_features
    assert compat.config_dict_features({}, "input_features") == {}
    assert compat.config_dict_normalization(d) == cfg.normalization_mapping
    assert compat.config_dict_normalization({"normalization_mapping": None}) == {}


def test_policy_config_from_cli(monkeypatch, fm_checkpoint):
    path = fm_checkpoint(state_dim=7, with_camera=True)
    monkeypatch.setattr(sys, "argv", ["prog", "--output_dir=x"])
    assert compat.policy_config_from_cli() is None
    steps = compat.read_policy_config(path).num_inference_steps + 1  # differs from the checkpoint's
    monkeypatch.setattr(sys, "argv", ["prog", f"--policy.path={path}",
                                      f"--policy.num_inference_steps={steps}"])
    cfg = compat.policy_config_from_cli()
    assert (cfg.type, cfg.num_inference_steps, cfg.pretrained_path) == ("flow_matching", steps, Path(path))


def test_fresh_parser_state_forgets_a_config_files_policy_path_and_restores_it(monkeypatch, tmp_path):
    from lerobot.configs import parser

    config = tmp_path / "run.json"
    config.write_text(json.dumps({"policy": {"path": "earlier/policy", "num_inference_steps": 3}}))
    monkeypatch.setattr(sys, "argv", ["prog"])
    with compat.fresh_parser_state():
        parser.extract_path_fields_from_config(str(config), ["policy"])  # what lerobot-train does with it
        assert (parser.get_path_arg("policy"), parser.get_yaml_overrides("policy")) == (
            "earlier/policy", ["--num_inference_steps=3"])
        with compat.fresh_parser_state():
            assert (parser.get_path_arg("policy"), parser.get_yaml_overrides("policy")) == (None, [])
            assert compat.policy_config_from_cli() is None
        assert parser.get_path_arg("policy") == "earlier/policy"  # restored
    assert parser.get_path_arg("policy") is None


def test_set_rollout_episode_length():
    class Env:
        pass

    env = Env()
    compat.set_rollout_episode_length(env, 7)
    assert env._max_episode_steps == 7  # the name LeRobot's rollout reads (checked by shim_problems)
