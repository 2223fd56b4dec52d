"""``lerobot-train`` (its ``main()``) that also writes, on every rank, a digest of the trained policy's
weights per top-level module (frozen FM, world model, EMA targets), to check that DDP keeps ranks identical.

Each rank writes its own file ``$RANK_DIGEST_DIR/rank<r>.txt`` (two processes printing to one shared stdout
pipe can lose a line to interleaving). Run under ``accelerate launch`` with the usual ``lerobot-train`` flags
(tests/test_accelerate.py)."""

import hashlib
import os
from pathlib import Path

import lerobot.scripts.lerobot_train as lerobot_train

_seen: dict = {}
_update_policy = lerobot_train.update_policy


def _spy(train_metrics, policy, *args, **kwargs):
    _seen["policy"] = policy  # the object lerobot-train trains (DDP-wrapped under accelerate)
    return _update_policy(train_metrics, policy, *args, **kwargs)


def digest_line(policy) -> str:
    wrapper = type(policy).__name__
    module = getattr(policy, "module", policy)
    groups: dict[str, hashlib._Hash] = {}
    for name, tensor in module.state_dict().items():
        group = name.split(".")[0] + ("/targets" if "_target" in name else "")
        data = tensor.detach().cpu().contiguous().numpy().tobytes()
        groups.setdefault(group, hashlib.sha256()).update(data)
    parts = " ".join(f"{g}={h.hexdigest()[:16]}" for g, h in sorted(groups.items()))
    return f"RANK_DIGEST rank={os.environ.get('RANK', '0')} wrapper={wrapper} {parts}"


if __name__ == "__main__":
    lerobot_train.update_policy = _spy
    lerobot_train.main()
    rank = os.environ.get("RANK", "0")
    out = Path(os.environ["RANK_DIGEST_DIR"]) / f"rank{rank}.txt"
    tmp = out.with_suffix(".tmp")
    tmp.write_text(digest_line(_seen["policy"]) + "\n")
    tmp.replace(out)  # complete or absent, never half-written
