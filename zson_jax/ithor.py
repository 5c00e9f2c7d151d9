"""Import of the AI2-THOR formats (object metadata, reachable positions) and the packaged compact scene file.

The raw files (../shared/data/ithor) are read only by `python -m zson_jax.data.package`, which writes
zson_jax/data/ithor_scenes.json.gz; at run time the project reads only that packaged file.
"""

from __future__ import annotations

import dataclasses
import gzip
import io
import json
import os
from importlib import resources
from pathlib import Path

import numpy as np

from zson_jax.errors import UserError
from zson_jax.vocab import ALL_SCENES, ROOM_TYPES, TRAIN_SCENES, room_of_scene

GRID = 0.25  # metres between reachable positions
PACKAGE_FILE = "ithor_scenes.json.gz"
PACKAGE_FORMAT = 1  # the packaged iTHOR file: the 120 floorplans, room and split from their names
IMPORT_FORMAT = 2  # `python -m zson_jax.scenes import`: any scenes, each with its room type and split


@dataclasses.dataclass
class SceneObject:
    object_id: str
    object_type: str
    center: np.ndarray  # (3,) axis-aligned box centre, metres
    size: np.ndarray  # (3,) axis-aligned box size
    openable: bool
    is_open: bool
    parents: tuple[str, ...]  # parentReceptacles, objectIds
    position: np.ndarray  # (3,) the object's pivot ("position")

    @property
    def lo(self):
        return self.center - self.size / 2

    @property
    def hi(self):
        return self.center + self.size / 2


@dataclasses.dataclass
class RawScene:
    name: str
    objects: list[SceneObject]  # Floor excluded (it bounds the room instead)
    floor_lo: np.ndarray  # (3,)
    floor_hi: np.ndarray
    reachable_alfred: np.ndarray  # (P, 2) x, z on the grid
    reachable_allenact: np.ndarray | None  # (P, 2) or None (scenes 26-30 of each room type)
    room_type: str | None = None  # an imported scene's room type; None: from the iTHOR name
    split: str | None = None  # an imported scene's "train" or "test"; None: from the iTHOR name

    @property
    def room(self) -> str:
        return self.room_type or room_of_scene(self.name)

    @property
    def is_train(self) -> bool:
        return self.split == "train" if self.split else self.name in TRAIN_SCENES


def _vec3(d, where):
    try:
        return np.array([float(d["x"]), float(d["y"]), float(d["z"])])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"malformed scene metadata {where}: expected {{x, y, z}}, got {str(d)[:60]}")


def parse_objects(meta, where: str):
    """AI2-THOR `event.metadata["objects"]` (a list, or a dict keyed by objectId) -> (objects, floor box)."""
    if isinstance(meta, dict):
        meta = list(meta.values())
    if not isinstance(meta, list) or not meta:
        raise UserError(f"malformed scene metadata {where}: expected a non-empty list of AI2-THOR objects")
    objects, floor = [], None
    for i, o in enumerate(meta):
        try:
            oid, otype, box = o["objectId"], o["objectType"], o["axisAlignedBoundingBox"]
            center, size = _vec3(box["center"], where), _vec3(box["size"], where)
        except (KeyError, TypeError):
            raise UserError(f"malformed scene metadata {where}: object {i} lacks objectId, objectType or "
                            f"axisAlignedBoundingBox")
        if not np.all(np.isfinite(center)) or not np.all(np.isfinite(size)) or np.any(size < 0):
            raise UserError(f"malformed scene metadata {where}: object {oid} has a non-finite or negative box")
        if otype == "Floor":
            floor = (center - size / 2, center + size / 2)
            continue
        position = _vec3(o["position"], where) if "position" in o else center
        objects.append(SceneObject(str(oid), str(otype), center, size, bool(o.get("openable", False)),
                                   bool(o.get("isOpen", False)), tuple(o.get("parentReceptacles") or ()), position))
    if floor is None:
        raise UserError(f"malformed scene metadata {where}: no Floor object gives the room's bounds")
    return objects, floor


def check_grid(points, where: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise UserError(f"malformed reachable file {where}: expected a non-empty (P, 2) array of x, z")
    off = np.abs(pts / GRID - np.round(pts / GRID)) > 1e-3
    if off.any():
        bad = pts[off.any(axis=1)][0]
        raise UserError(f"reachable file {where} has {int(off.any(axis=1).sum())} off-grid points (first: x="
                        f"{bad[0]}, z={bad[1]}; the grid is {GRID} m)")
    return np.unique(np.round(pts / GRID).astype(np.int64), axis=0) * GRID


def load_raw_scene(raw_dir: str | Path, scene: str) -> RawScene:
    """Read one floorplan from the raw data layout of ../shared/data."""
    raw = Path(raw_dir)
    room_of_scene(scene)
    obj_path = raw / "ithor" / "objects" / f"{scene}.json"
    try:
        meta = json.loads(obj_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"cannot read scene metadata {obj_path}: {e}")
    objects, (flo, fhi) = parse_objects(meta, str(obj_path))
    alfred_path = raw / "ithor" / "reachable_alfred" / f"{scene}-layout.npy"
    try:
        alfred = check_grid(np.load(alfred_path), str(alfred_path))
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read reachable file {alfred_path}: {e}")
    allen_path = raw / "ithor" / "reachable_allenact" / f"{scene}.json"
    allen = None
    if allen_path.exists():
        try:
            allen = check_grid(json.loads(allen_path.read_text())["points_xz"], str(allen_path))
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise UserError(f"malformed reachable file {allen_path}: {e}")
    return RawScene(scene, objects, flo, fhi, alfred, allen)


# --- user scenes: AI2-THOR dumps of any houses (`python -m zson_jax.scenes import`) ----------------------

def read_reachable(path: Path) -> np.ndarray:
    """A reachable-position file: JSON (GetReachablePositions' list of {x, y, z}, a list of [x, z] pairs, or
    {"points_xz": ...}) or .npy ((P, 2) x, z) -> (P, 2) on the 0.25 m grid."""
    try:
        if path.suffix == ".npy":
            pts = np.load(path)
        else:
            doc = json.loads(path.read_text())
            if isinstance(doc, dict):
                doc = doc.get("points_xz", doc.get("positions"))
            if isinstance(doc, list) and doc and isinstance(doc[0], dict):
                pts = [[float(p["x"]), float(p["z"])] for p in doc]
            else:
                pts = doc
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"malformed reachable file {path}: {e} (expected a list of {{x, y, z}} or [x, z])")
    try:
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"malformed reachable file {path}: expected a list of {{x, y, z}} or [x, z]")
    return check_grid(pts, str(path))


def import_scene(name: str, objects_file: Path, reachable_file: Path, room: str, split: str) -> RawScene:
    """One user scene from its object-metadata dump (event.metadata["objects"], or the whole metadata dict)."""
    try:
        meta = json.loads(objects_file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"cannot read scene metadata {objects_file}: {e}")
    if isinstance(meta, dict) and "objects" in meta:
        meta = meta["objects"]
    objects, (flo, fhi) = parse_objects(meta, str(objects_file))
    return RawScene(name, objects, flo, fhi, read_reachable(reachable_file), None, room, split)


# --- the packaged compact file --------------------------------------------------------------------------

def _r(x):
    return [round(float(v), 4) for v in x]


def scene_to_json(s: RawScene) -> dict:
    extra = {"room": s.room_type, "split": s.split} if s.room_type else {}
    return {**extra,
        "floor": [_r(s.floor_lo), _r(s.floor_hi)],
        "objects": [[o.object_id, o.object_type, _r(o.center), _r(o.size), int(o.openable), int(o.is_open),
                     list(o.parents), _r(o.position)] for o in s.objects],
        "reachable_alfred": np.round(s.reachable_alfred / GRID).astype(int).tolist(),
        "reachable_allenact": None if s.reachable_allenact is None
        else np.round(s.reachable_allenact / GRID).astype(int).tolist(),
    }


def scene_from_json(name: str, d: dict, where: str) -> RawScene:
    try:
        objects = [SceneObject(o[0], o[1], np.array(o[2], float), np.array(o[3], float), bool(o[4]), bool(o[5]),
                               tuple(o[6]), np.array(o[7], float)) for o in d["objects"]]
        allen = d["reachable_allenact"]
        return RawScene(name, objects, np.array(d["floor"][0], float), np.array(d["floor"][1], float),
                        np.array(d["reachable_alfred"], float).reshape(-1, 2) * GRID,
                        None if allen is None else np.array(allen, float).reshape(-1, 2) * GRID,
                        d.get("room"), d.get("split"))
    except (KeyError, IndexError, TypeError, ValueError):
        raise UserError(f"malformed scene file {where}: scene {name} is not in the packaged format")


def write_package(scenes: list[RawScene], path: str | Path, provenance: dict, fmt: int = PACKAGE_FORMAT) -> None:
    doc = {"format": fmt, "provenance": provenance, "scenes": {s.name: scene_to_json(s) for s in scenes}}
    text = json.dumps(doc, separators=(",", ":"), sort_keys=True).encode()
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, compresslevel=9) as f:  # mtime=0: byte-reproducible
        f.write(text)
    Path(path).write_bytes(buf.getvalue())


def package_path() -> Path:
    """The packaged scene file, or the file named by $ZSON_SCENE_FILE (for a modified scene set)."""
    return Path(os.environ.get("ZSON_SCENE_FILE") or str(resources.files("zson_jax.data").joinpath(PACKAGE_FILE)))


def read_package(path: str | Path | None = None) -> dict[str, RawScene]:
    path = Path(path) if path else package_path()
    try:
        doc = json.loads(gzip.decompress(path.read_bytes()))
    except (OSError, EOFError, ValueError, gzip.BadGzipFile) as e:
        raise UserError(f"missing or corrupted scene file {path}: {e}")
    if not isinstance(doc, dict) or doc.get("format") not in (PACKAGE_FORMAT, IMPORT_FORMAT) or \
            not isinstance(doc.get("scenes"), dict):
        raise UserError(f"malformed scene file {path}: not a zson_jax scene package (format {PACKAGE_FORMAT} "
                        f"or {IMPORT_FORMAT})")
    if doc["format"] == IMPORT_FORMAT:  # in room-type order, each room's scenes in the file's order
        scenes = {name: scene_from_json(name, d, str(path)) for name, d in doc["scenes"].items()}
        bad = [n for n, sc in scenes.items() if sc.room_type not in ROOM_TYPES or sc.split not in ("train", "test")]
        if bad:
            raise UserError(f"malformed scene file {path}: scene {bad[0]} lacks a room type of {', '.join(ROOM_TYPES)} "
                            f"or a split (train or test)")
        return {n: scenes[n] for r in ROOM_TYPES for n in scenes if scenes[n].room_type == r}
    missing = [s for s in ALL_SCENES if s not in doc["scenes"]]
    if missing:
        raise UserError(f"malformed scene file {path}: {len(missing)} scenes missing (first {missing[0]})")
    return {name: scene_from_json(name, doc["scenes"][name], str(path)) for name in ALL_SCENES}
