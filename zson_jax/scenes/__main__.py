"""`python -m zson_jax.scenes summary|visible|show|export-offline ...`: inspect the compiled bank, list what a pose
sees, draw it, write the scenes in the SAVN-family offline layout (`export-offline out=DIR [scenes=A,B,...]`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from zson_jax.errors import UserError, cli
from zson_jax.ithor import read_package
from zson_jax.scene_pictures import show_pose
from zson_jax.scenes import load_bank, scene_index, summary, visible_objects


def export_offline(settings: list[str]) -> int:
    from tqdm import tqdm

    from zson_jax.offline import export_scene
    from zson_jax.vocab import ALL_SCENES

    opts = {}
    for kv in settings:
        k, sep, v = kv.partition("=")
        if not sep or k not in ("out", "scenes"):
            raise UserError(f"export-offline takes out=DIR [scenes=A,B,...], not {kv!r}")
        opts[k] = v
    if not opts.get("out"):
        raise UserError("export-offline needs out=DIR")
    names = opts["scenes"].split(",") if opts.get("scenes") else list(ALL_SCENES)
    for n in names:
        scene_index(n)  # an unknown name: one line with the closest
    out = Path(opts["out"])
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"out={opts['out']}: {e.strerror}")
    raw = read_package()
    total = 0
    for n in tqdm(names, unit="scene", dynamic_ncols=True, disable=None):
        total += sum(export_scene(raw[n], out).values())
    print(f"wrote {len(names)} scene(s) to {out} ({total / 2**20:.1f} MiB)")
    return 0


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
    x = sub.add_parser("export-offline", help="the scenes in the SAVN / MJOLNIR / SSNet offline layout")
    x.add_argument("settings", nargs="*", help="out=DIR [scenes=FloorPlan1,FloorPlan2,...] (default: all 120)")
    args = ap.parse_args(argv)
    if args.cmd == "export-offline":
        return export_offline(args.settings)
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
