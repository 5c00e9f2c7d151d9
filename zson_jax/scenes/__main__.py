"""`python -m zson_jax.scenes summary|visible|show ...`: inspect the compiled bank, list what a pose sees, draw it."""

from __future__ import annotations

import argparse
import json
import sys

from zson_jax.errors import UserError, cli
from zson_jax.ithor import read_package
from zson_jax.scene_pictures import show_pose
from zson_jax.scenes import load_bank, scene_index, summary, visible_objects


@cli
def main(argv) -> int:
    ap = argparse.ArgumentParser(prog="python -m zson_jax.scenes", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("summary", help="scene bank statistics")
    s.add_argument("--json", action="store_true")
    s.add_argument("--no-cache", action="store_true", help="compile from scratch, ignore and keep the cache")
    for name in ("visible", "show"):
        p = sub.add_parser(name)
        p.add_argument("scene")
        p.add_argument("pose", nargs="*", type=float, help="X Z ROTATION HORIZON")
        if name == "visible":
            p.add_argument("--json", action="store_true")
        else:
            p.add_argument("--out", default=None, help="PNG path (default SCENE[_pose].png)")
            p.add_argument("--grid", action="store_true", help="add ZS-Baseline's 7 x 7 view grid of the pose")
    args = ap.parse_args(argv)
    if args.cmd == "summary":
        bank, info = load_bank(use_cache=not args.no_cache, verbose=True)
        out = summary(bank, info)
        print(json.dumps(out) if args.json else json.dumps(out, indent=1))
        return 0
    scene_index(args.scene)
    raw = read_package()[args.scene]
    if args.cmd == "visible":
        if len(args.pose) != 4:
            raise UserError("visible needs the pose: SCENE X Z ROTATION HORIZON")
        objs = visible_objects(raw, *args.pose)
        if args.json:
            print(json.dumps(objs))
        else:
            for o in objs:
                print(f"{o['objectType']:>16} {str(o['vocab_class']):>16} box={o['box']} d={o['distance']}")
        return 0
    if len(args.pose) not in (0, 4):
        raise UserError("show takes SCENE or SCENE X Z ROTATION HORIZON")
    path = show_pose(raw, args.pose or None, args.out, grid=args.grid)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
