"""Golden checkpoints of both policies in tests/artifacts/, written by tests/artifacts/make_golden.py.

Format: a policy built from the committed ``config.json`` has exactly the committed ``model.safetensors``
state_dict (names, shapes, dtypes), and the config the code writes back is the committed one field by field.
Numbers: ``from_pretrained`` of the committed checkpoint gives the stored outputs on the committed batch
(``make_golden.fm_outputs``: sampled FM chunks with a seeded generator and the FM loss; ``flowmpc_outputs``:
the world-model losses and one ``plan`` call with a seeded generator).

Tolerance atol = rtol = 1e-6, not 0: run to run on one machine the outputs are bit-identical, but other CPUs
and torch builds may block and vectorise float32 reductions (matmul, convolution, sums) differently, which
moves the last bits; 1e-6 is a few float32 ulp at 1, far below what any change of the computation gives.
"""

import importlib.util
import json
from pathlib import Path

import draccus
import pytest
import torch
from safetensors.torch import load_file

from lerobot.configs import PreTrainedConfig

from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
_spec = importlib.util.spec_from_file_location("make_golden", ARTIFACTS / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)

POLICIES = {"flow_matching": FlowMatchingPolicy, "flowmpc": FlowMPCPolicy}
OUTPUTS = {"flow_matching": make_golden.fm_outputs, "flowmpc": make_golden.flowmpc_outputs}
ATOL = RTOL = 1e-6
FIX = "if the change is intended, run `python tests/artifacts/make_golden.py` and commit what it rewrites"


@pytest.fixture
def one_thread():
    """make_golden.py computes with one thread; so does the check (another count may reorder reductions)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _diff(a: dict, b: dict) -> str:
    added, removed = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
    changed = sorted(k for k in a.keys() & b.keys() if a[k] != b[k])
    return f"added {added}, removed {removed}, changed {changed}"


@pytest.mark.parametrize("name", POLICIES)
def test_checkpoint_format_is_unchanged(name):
    ckpt = ARTIFACTS / name
    committed = json.loads((ckpt / "config.json").read_text())
    try:
        config = PreTrainedConfig.from_pretrained(ckpt)
    except Exception as e:  # e.g. a field of the committed config.json no longer exists
        pytest.fail(f"{name} config.json no longer loads ({type(e).__name__}: {e}): {FIX}".replace("\n", " "))
    written = json.loads(json.dumps(draccus.encode(config, PreTrainedConfig)))  # what save_pretrained writes
    assert written == committed, f"{name} config.json fields changed ({_diff(written, committed)}): {FIX}"

    kwargs = {"_from_checkpoint": True} if name == "flowmpc" else {}
    built = {k: (tuple(v.shape), v.dtype) for k, v in POLICIES[name](config, **kwargs).state_dict().items()}
    stored = {k: (tuple(v.shape), v.dtype) for k, v in load_file(ckpt / "model.safetensors").items()}
    assert built == stored, f"{name} state_dict changed ({_diff(built, stored)}): {FIX}"


@pytest.mark.parametrize("name", POLICIES)
def test_outputs_equal_the_golden_ones(name, one_thread):
    golden = load_file(ARTIFACTS / name / make_golden.GOLDEN)
    inputs = {k.removeprefix("input."): v for k, v in golden.items() if k.startswith("input.")}
    want = {k.removeprefix("output."): v for k, v in golden.items() if k.startswith("output.")}
    policy = POLICIES[name].from_pretrained(ARTIFACTS / name, strict=True)
    got = OUTPUTS[name](policy, inputs)
    assert sorted(got) == sorted(want), f"{name} outputs {sorted(got)} vs golden {sorted(want)}: {FIX}"
    for key, expected in want.items():
        value = got[key].detach()
        assert value.shape == expected.shape and value.dtype == expected.dtype, (
            f"{name} output {key!r} is {value.dtype} {tuple(value.shape)}, golden {expected.dtype} "
            f"{tuple(expected.shape)}: {FIX}"
        )
        err = (value - expected).abs().max().item()
        assert torch.allclose(value, expected, rtol=RTOL, atol=ATOL), (
            f"{name} output {key!r} differs from the golden one by up to {err:.3g}: {FIX}"
        )
    # the fixed inputs are what make_golden.py builds (so regenerating keeps the same batch)
    fresh = make_golden.fm_inputs() if name == "flow_matching" else make_golden.flowmpc_inputs()
    same = fresh.keys() == inputs.keys() and all(torch.equal(fresh[k], inputs[k]) for k in inputs)
    assert same, f"{name}: make_golden.py no longer builds the committed input batch: {FIX}"
