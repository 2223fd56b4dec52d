"""A generated stand-in for ManiSkill's YCB object set, so that PickSingleYCB-v1 runs without the download.

ManiSkill's PickSingleYCB-v1 samples one model id per episode from
``<MS_ASSET_DIR>/data/assets/mani_skill2_ycb/info_pick_v0.json`` (per id: ``bbox``, ``scales``,
``density``) and builds it from ``models/<id>/collision.ply`` (convex collision) and
``models/<id>/textured.obj`` (visual).
``write_standin_assets`` writes a handful of simple shapes of different sizes in exactly that layout, plus
a ``STANDIN.json`` marker. Results with it are stand-in results and are labelled so (``object_set``): never
call them YCB. With the real assets (``python -m mani_skill.utils.download_asset ycb``) nothing changes.

    python -m lerobot_flowmpc.envs.ycb_standin --output_dir=outputs/ycb_standin
    MS_ASSET_DIR=outputs/ycb_standin flowmpc-collect --env.task=PickSingleYCB-v1 --dataset.root=...

``MS_ASSET_DIR`` is read when ManiSkill is imported, so it must be set before the command starts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.compat import reports_errors

# ManiSkill's YCB folder inside its data folder (ASSET_DIR = $MS_ASSET_DIR/data, default ~/.maniskill/data).
YCB_DIR = Path("assets") / "mani_skill2_ycb"
MARKER = "STANDIN.json"
# id -> (shape, sizes in m): box (x, y, z extents), cylinder (radius, height), sphere (radius). Sizes span
# the graspable YCB range (the Panda gripper opens 8 cm). No 4 cm cube: with one, PickSingleYCB-v1 crashed
# the CPU simulator (segmentation fault) at its third reset here, a 4.5 cm one does not.
SHAPES: dict[str, tuple[str, tuple[float, ...]]] = {
    "standin_box_45mm": ("box", (0.045, 0.045, 0.045)),
    "standin_box_3x6x5cm": ("box", (0.03, 0.06, 0.05)),
    "standin_cylinder_r2cm_h8cm": ("cylinder", (0.02, 0.08)),
    "standin_cylinder_r3cm_h4cm": ("cylinder", (0.03, 0.04)),
    "standin_sphere_r25mm": ("sphere", (0.025,)),
}
# Flat grey-blue so that stand-in frames never look like YCB textures.
COLOR = (90, 110, 160, 255)


def _mesh(shape: str, sizes: tuple[float, ...]):
    import trimesh

    if shape == "box":
        mesh = trimesh.creation.box(extents=sizes)
    elif shape == "cylinder":
        mesh = trimesh.creation.cylinder(radius=sizes[0], height=sizes[1], sections=32)
    elif shape == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=sizes[0])
    else:
        raise ValueError(f"unknown stand-in shape {shape!r}: use box, cylinder or sphere")
    mesh.visual.face_colors = COLOR
    return mesh  # centred on the origin, like the object pose ManiSkill reports


def write_standin_assets(asset_dir: str | Path, shapes: dict[str, tuple[str, tuple[float, ...]]] = SHAPES
                         ) -> Path:
    """Write the stand-in object set under ``asset_dir`` (an ``MS_ASSET_DIR``); returns its YCB folder.
    The folder is written whole or not at all; an existing one is refused."""
    target = Path(asset_dir) / "data" / YCB_DIR
    if target.exists():
        raise FileExistsError(f"{target} exists: pass another --output_dir, or delete it to write it again")
    info = {}
    with atomic_dir(target) as tmp:
        for model_id, (shape, sizes) in shapes.items():
            mesh = _mesh(shape, sizes)
            model_dir = tmp / "models" / model_id
            model_dir.mkdir(parents=True)
            mesh.export(model_dir / "collision.ply")
            mesh.export(model_dir / "textured.obj")
            low, high = mesh.bounds  # (3,), (3,)
            info[model_id] = {"bbox": {"min": low.tolist(), "max": high.tolist()}, "scales": [1.0],
                              "density": 1000}
        (tmp / "info_pick_v0.json").write_text(json.dumps(info, indent=2))
        (tmp / MARKER).write_text(json.dumps({"object_set": "standin", "shapes": shapes}, indent=2))
    return target


def object_set(task: str) -> str | None:
    """For PickSingleYCB-v1 the object set in ManiSkill's asset folder ("standin" or "ycb"), else None."""
    if task != "PickSingleYCB-v1":
        return None
    from mani_skill import ASSET_DIR

    return "standin" if (Path(ASSET_DIR) / YCB_DIR / MARKER).is_file() else "ycb"


@dataclass
class StandinConfig:
    """Write the generated stand-in object set for PickSingleYCB-v1 (not YCB) in ManiSkill's layout."""

    # New asset folder to write (use it as MS_ASSET_DIR).
    output_dir: Path = Path("outputs/ycb_standin")

    @reports_errors
    def __post_init__(self) -> None:
        if (Path(self.output_dir) / "data" / YCB_DIR).exists():
            raise ValueError(f"output_dir={self.output_dir}: it already holds data/{YCB_DIR}; pass a new "
                             "--output_dir")


def main(argv: list[str] | None = None) -> Path:
    from lerobot_flowmpc.cli_config import parse_cli

    cfg = parse_cli(StandinConfig, argv)
    target = write_standin_assets(cfg.output_dir)
    print(f"wrote {len(SHAPES)} stand-in objects (not YCB) to {target}; use them with "
          f"MS_ASSET_DIR={cfg.output_dir}")
    return target


if __name__ == "__main__":
    main()
