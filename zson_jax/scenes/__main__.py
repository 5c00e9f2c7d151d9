"""`python -m zson_jax.scenes summary|visible|show|export-offline ...`: inspect the compiled bank, list what a pose
sees, draw it, write the scenes in the SAVN-family offline layout (`export-offline out=DIR [scenes=A,B,...]`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from zson_jax.errors import UserError, cli, closest
from zson_jax.ithor import read_package
from zson_jax.scene_pictures import show_pose
from zson_jax.scenes import load_bank, scene_index, summary, visible_objects


def key_values(settings: list[str], allowed: tuple, usage: str) -> dict:
    opts = {}
    for kv in settings:
        k, sep, v = kv.partition("=")
        if not sep or k not in allowed:
            raise UserError(f"{usage}, not {kv!r}" + (closest(k, allowed) if sep else ""))
        opts[k] = v
    return opts


def import_scenes(settings: list[str]) -> int:
    """objects=DIR (one SCENE.json per scene) reachable=DIR (SCENE.json or SCENE.npy) out=FILE [rooms=FILE]:
    a scene file that `train bank=FILE` and `evaluate` read. rooms=FILE.json gives each scene's room type and
    split, {"SCENE": {"room": "Kitchen", "split": "train"}, ...}; iTHOR FloorPlan names need none."""
    from zson_jax.ithor import IMPORT_FORMAT, import_scene, write_package
    from zson_jax.vocab import ALL_SCENES, ROOM_TYPES, TRAIN_SCENES, room_of_scene

    usage = "import takes objects=DIR reachable=DIR out=FILE.json.gz [rooms=FILE.json]"
    opts = key_values(settings, ("objects", "reachable", "out", "rooms"), usage)
    missing = [k for k in ("objects", "reachable", "out") if not opts.get(k)]
    if missing:
        raise UserError(f"{usage} (missing {', '.join(missing)})")
    objects_dir, reach_dir, out = Path(opts["objects"]), Path(opts["reachable"]), Path(opts["out"])
    for d in (objects_dir, reach_dir):
        if not d.is_dir():
            raise UserError(f"{d} is not a directory")
    files = sorted(objects_dir.glob("*.json"))
    if not files:
        raise UserError(f"{objects_dir} holds no SCENE.json object dumps")
    rooms = {}
    if opts.get("rooms"):
        try:
            rooms = json.loads(Path(opts["rooms"]).read_text())
            assert isinstance(rooms, dict)
        except (OSError, json.JSONDecodeError, AssertionError) as e:
            raise UserError(f"malformed rooms file {opts['rooms']}: {e or 'expected {SCENE: {room, split}}'}")
    scenes = []
    for f in files:
        name = f.stem
        if name in rooms:
            entry = rooms[name]
            room, split = (entry.get("room"), entry.get("split")) if isinstance(entry, dict) else (None, None)
            if room not in ROOM_TYPES or split not in ("train", "test"):
                raise UserError(f"rooms file {opts['rooms']}: scene {name} needs \"room\" (one of "
                                f"{', '.join(ROOM_TYPES)}) and \"split\" (train or test)")
        elif name in ALL_SCENES:
            room, split = room_of_scene(name), "train" if name in TRAIN_SCENES else "test"
        else:
            raise UserError(f"scene {name}: its room type and split are unknown; give rooms=FILE.json with "
                            f"{{\"{name}\": {{\"room\": \"Kitchen\", \"split\": \"train\"}}}}")
        reach = next((p for p in (reach_dir / f"{name}.json", reach_dir / f"{name}.npy") if p.exists()), None)
        if reach is None:
            raise UserError(f"no reachable positions for {name}: {reach_dir / name}.json or .npy")
        scenes.append(import_scene(name, f, reach, room, split))
    if not any(sc.split == "train" for sc in scenes) or not any(sc.split == "test" for sc in scenes):
        raise UserError("the scene set needs training and test scenes (a split of train and one of test)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_package(scenes, out, {"imported_from": {"objects": str(objects_dir), "reachable": str(reach_dir)}},
                      fmt=IMPORT_FORMAT)
    except OSError as e:
        raise UserError(f"out={out}: {e.strerror}")
    bank, info = load_bank(out, verbose=True)  # compiled now: a scene that cannot be used fails here
    res = summary(bank, info)
    print(json.dumps({"scene_file": str(out), "scenes": res["scenes"], "train_scenes": res["train_scenes"],
                      "test_scenes": res["test_scenes"]}))
    return 0


def export_offline(settings: list[str]) -> int:
    from tqdm import tqdm

    from zson_jax.offline import export_scene

    opts = key_values(settings, ("out", "scenes", "bank"), "export-offline takes out=DIR [scenes=A,B,...] [bank=FILE]")
    if not opts.get("out"):
        raise UserError("export-offline needs out=DIR")
    raw = read_package(opts.get("bank") or None)
    names = opts["scenes"].split(",") if opts.get("scenes") else list(raw)
    for n in names:
        if n not in raw:
            raise UserError(f"unknown scene {n!r}" + closest(n, raw))
    out = Path(opts["out"])
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"out={opts['out']}: {e.strerror}")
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
    i = sub.add_parser("import", help="compile AI2-THOR object dumps and reachable positions into a scene file")
    i.add_argument("settings", nargs="*", help="objects=DIR reachable=DIR out=FILE.json.gz [rooms=FILE.json]")
    x = sub.add_parser("export-offline", help="the scenes in the SAVN / MJOLNIR / SSNet offline layout")
    x.add_argument("settings", nargs="*", help="out=DIR [scenes=FloorPlan1,FloorPlan2,...] (default: all 120)")
    args = ap.parse_args(argv)
    if args.cmd == "export-offline":
        return export_offline(args.settings)
    if args.cmd == "import":
        return import_scenes(args.settings)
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
