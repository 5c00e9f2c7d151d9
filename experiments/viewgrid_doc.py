"""Draw ZS-Baseline's view grids beside the frame and map of the same poses (docs/img/viewgrid_*.png), the poses
of docs/scenes.md's pictures: `python experiments/viewgrid_doc.py`."""

from pathlib import Path

from zson_jax.ithor import read_package
from zson_jax.scene_pictures import show_pose

ROOT = Path(__file__).resolve().parent.parent
POSES = [("FloorPlan1", (-1.0, 0.5, 270.0, 30.0)), ("FloorPlan201", None), ("FloorPlan301", None),
         ("FloorPlan401", None)]


def main():
    raw = read_package()
    for name, pose in POSES:
        out = show_pose(raw[name], pose, ROOT / "docs" / "img" / f"viewgrid_{name}.png", grid=True)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
