"""The scene compiler: 120 iTHOR floorplans -> one bank of fixed-size arrays that jitted code indexes.

Per scene: reachable positions (cleaned, largest connected component) x 8 rotations x 2 horizons form the
pose graph; `next_pose[pose, action]` is its transition table; every pose carries its detections (at most
K visible vocabulary classes with [xc, yc, area]), a bitmask of the targets it succeeds for, and the
shortest-path length L to the success poses of each target of its room type.

All scenes' poses are packed back to back along one pose axis (`pose_offset`, `num_poses` give each
scene's slice), so no padding is spent on small rooms and `next_pose` holds global pose indices.

CLI: `python -m zson_jax.scenes summary|visible|show ...` (`zson_jax/scenes/__main__.py`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
from flax import struct

from zson_jax import geometry as geo
from zson_jax.actions import NUM_ACTIONS
from zson_jax.errors import UserError, closest
from zson_jax.ithor import GRID, RawScene, package_path, read_package
from zson_jax.recent import Recent
from zson_jax.vocab import (ALL_SCENES, MAX_TARGETS_PER_ROOM, ROOM_TYPES, TARGET_INDEX, TARGETS, TARGETS_BY_ROOM,
                            VOCAB, vocab_class)

NUM_ROT, NUM_HOR = len(geo.ROTATIONS), len(geo.HORIZONS)
POSES_PER_POSITION = NUM_ROT * NUM_HOR
UNREACHABLE = 32000  # L of a pose from which the target cannot be reached (or a target absent)
# A floor-standing obstacle: a box whose bottom is below this height (metres) and whose top is above it.
OBSTACLE_HEIGHT = 0.15
COMPILER_VERSION = "1"


def pose_index(pos, rot, hor):
    return (pos * NUM_ROT + rot) * NUM_HOR + hor


@struct.dataclass
class SceneBank:
    """All 120 scenes as arrays (numpy on the host; jnp once `jax.device_put`). N = total poses."""

    next_pose: np.ndarray  # (N, 6) int32, global pose index after each action (Done: itself)
    det_class: np.ndarray  # (N, K) int32 vocabulary index of each visible class, -1 pads
    det_feat: np.ndarray  # (N, K, 3) float32 [xc, yc, area], zeros on pads
    success: np.ndarray  # (N,) int32 bitmask over the 22 targets (bit TARGET_INDEX) visible from the pose
    L: np.ndarray  # (N, 6) int32 shortest path in poses (moves + 1) to success, per target slot of the room
    pose_offset: np.ndarray  # (S,) int32 first pose of each scene
    num_poses: np.ndarray  # (S,) int32
    num_positions: np.ndarray  # (S,) int32
    room: np.ndarray  # (S,) int32 index into ROOM_TYPES
    is_train: np.ndarray  # (S,) bool
    target_ok: np.ndarray  # (S, 6) bool: target slot present and success reachable from the start poses
    target_id: np.ndarray  # (S, 6) int32 TARGET_INDEX of each slot, -1 pads
    positions: np.ndarray  # (sum positions, 2) float32 x, z; scene s's are at pose_offset[s] // 16 onwards


# --- positions -----------------------------------------------------------------------------------------

def move_delta(rot):
    """Grid step of MoveAhead at rotation index rot: at diagonal headings x and z both change by one cell."""
    th = np.deg2rad(geo.ROTATIONS[rot])
    return int(np.round(np.sin(th))), int(np.round(np.cos(th)))


def corrupt_box(o) -> bool:
    """A few 5.0 boxes are stretched to the world origin (FloorPlan204's Window spans the whole room): a box
    with a face on x = 0 or z = 0 whose centre is over a metre from the object's own position."""
    on_origin = np.any(np.abs(np.concatenate([o.lo[[0, 2]], o.hi[[0, 2]]])) < 0.005)
    return bool(on_origin and np.linalg.norm((o.center - o.position)[[0, 2]]) > 1.0)


def usable_objects(scene: RawScene) -> RawScene:
    """The scene without its corrupt boxes (they neither occlude nor get detected)."""
    import dataclasses
    return dataclasses.replace(scene, objects=[o for o in scene.objects if not corrupt_box(o)])


def clean_positions(scene: RawScene) -> tuple[np.ndarray, dict]:
    """Union of both reachable sets, minus points off the floor or inside a floor-standing obstacle of the
    5.0 layout, then the largest connected component under MoveAhead (8-neighbour grid moves)."""
    pts = scene.reachable_alfred if scene.reachable_allenact is None else np.concatenate(
        [scene.reachable_alfred, scene.reachable_allenact])
    cells = np.unique(np.round(pts / GRID).astype(np.int64), axis=0)
    xz = cells * GRID
    on_floor = ((xz[:, 0] > scene.floor_lo[0]) & (xz[:, 0] < scene.floor_hi[0])
                & (xz[:, 1] > scene.floor_lo[2]) & (xz[:, 1] < scene.floor_hi[2]))
    blocked = np.zeros(len(cells), bool)
    for o in scene.objects:
        if o.lo[1] < OBSTACLE_HEIGHT < o.hi[1]:
            blocked |= ((xz[:, 0] > o.lo[0]) & (xz[:, 0] < o.hi[0]) & (xz[:, 1] > o.lo[2]) & (xz[:, 1] < o.hi[2]))
    keep = on_floor & ~blocked
    cells_k = cells[keep]
    index = {tuple(c): i for i, c in enumerate(cells_k.tolist())}
    comp = -np.ones(len(cells_k), int)
    ncomp = 0
    for s in range(len(cells_k)):
        if comp[s] >= 0:
            continue
        comp[s], stack = ncomp, [s]
        while stack:
            i = stack.pop()
            cx, cz = cells_k[i]
            for dx in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    j = index.get((cx + dx, cz + dz))
                    if j is not None and comp[j] < 0:
                        comp[j] = ncomp
                        stack.append(j)
        ncomp += 1
    sizes = np.bincount(comp, minlength=1)
    main = comp == np.argmax(sizes)
    cells_f = cells_k[main]
    order = np.lexsort((cells_f[:, 1], cells_f[:, 0]))
    stats = {"raw": int(len(cells)), "off_floor": int((~on_floor).sum()), "in_obstacle": int((on_floor & blocked).sum()),
             "outside_component": int((~main).sum()), "kept": int(main.sum())}
    return cells_f[order] * GRID, stats


def transitions(positions: np.ndarray) -> np.ndarray:
    """(P * 16, 6) local next pose: impossible actions (a move off the graph, looks past 0/30) stay put."""
    cells = np.round(positions / GRID).astype(np.int64)
    index = {tuple(c): i for i, c in enumerate(cells.tolist())}
    P = len(cells)
    pos, rot, hor = np.meshgrid(np.arange(P), np.arange(NUM_ROT), np.arange(NUM_HOR), indexing="ij")
    pos, rot, hor = pos.ravel(), rot.ravel(), hor.ravel()
    here = pose_index(pos, rot, hor)
    nxt = np.repeat(here[:, None], NUM_ACTIONS, axis=1)
    for r in range(NUM_ROT):
        dx, dz = move_delta(r)
        tgt = np.array([index.get((c[0] + dx, c[1] + dz), -1) for c in cells.tolist()])
        sel = rot == r
        ok = tgt[pos[sel]] >= 0
        nxt[np.flatnonzero(sel)[ok], 0] = pose_index(tgt[pos[sel]][ok], r, hor[sel][ok])
    nxt[:, 1] = pose_index(pos, (rot - 1) % NUM_ROT, hor)
    nxt[:, 2] = pose_index(pos, (rot + 1) % NUM_ROT, hor)
    nxt[:, 3] = pose_index(pos, rot, np.maximum(hor - 1, 0))
    nxt[:, 4] = pose_index(pos, rot, np.minimum(hor + 1, NUM_HOR - 1))
    return nxt


def shortest_paths(next_pose: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """L per pose: 1 + the fewest actions to reach a goal pose (so a goal pose has L = 1, its Done);
    UNREACHABLE where no goal can be reached. next_pose (N, A) local, goal (N, T) bool -> (N, T)."""
    d = np.where(goal, 0, UNREACHABLE).astype(np.int64)
    while True:  # Bellman-Ford on unit costs = breadth-first layers, vectorised over poses and targets
        nd = np.minimum(d, d[next_pose].min(axis=1) + 1)
        if np.array_equal(nd, d):
            break
        d = nd
    return np.where(d >= UNREACHABLE, UNREACHABLE, d + 1)


# --- visibility ------------------------------------------------------------------------------------------

class SceneGeometry:
    """The per-scene object arrays the visibility test needs."""

    def __init__(self, scene: RawScene):
        objs = scene.objects
        self.objects = objs
        self.lo = np.stack([o.lo for o in objs])
        self.hi = np.stack([o.hi for o in objs])
        self.cls = np.array([vocab_class(o.object_type) for o in objs])
        self.target = np.array([TARGET_INDEX.get(o.object_type, -1) for o in objs])
        by_id = {o.object_id: i for i, o in enumerate(objs)}
        O = len(objs)
        self.excluded = np.eye(O, dtype=bool)  # excluded[i, j]: box j never occludes object i
        self.ancestors = np.zeros((O, O), bool)  # ancestors[i, j]: j is in i's chain of parent receptacles
        self.hidden = np.zeros(O, bool)
        parents = [[by_id[p] for p in o.parents if p in by_id] for o in objs]
        for i, o in enumerate(objs):
            # The whole chain of receptacles (a mug in a SinkBasin in a Sink in a CounterTop): a box cannot
            # hide what it holds, and the countertop's box spans the sink's hole.
            todo, chain = list(parents[i]), set()
            while todo:
                j = todo.pop()
                if j not in chain and j != i:
                    chain.add(j)
                    todo.extend(parents[j])
            for j in chain:
                self.excluded[i, j] = self.ancestors[i, j] = True
                p = objs[j]
                if (p.openable and not p.is_open and p.object_type not in geo.NO_ENCLOSURE
                        and geo.inside(o.center, p.lo, p.hi, margin=0.01)):
                    self.hidden[i] = True
        self.excluded[:, np.array([o.object_type in geo.NON_OCCLUDING for o in objs])] = True
        self.samples = geo.box_samples(self.lo, self.hi)  # (O, S, 3)
        self.S = self.samples.shape[1]

    def visibility(self, positions: np.ndarray, distance: float = geo.VISIBILITY_DISTANCE):
        """positions (P, 2) -> visible (P, 8, 2, O) bool and boxes (P, 8, 2, O, 4) float (pixels); `distance`
        stands for the 1.5 m of the test's second condition."""
        P, O, S = len(positions), len(self.objects), self.S
        cam = np.stack([positions[:, 0], np.full(P, geo.EYE_HEIGHT), positions[:, 1]], -1)
        q = self.samples.reshape(-1, 3)
        obj_of = np.repeat(np.arange(O), S)
        dist = geo.norm3(q[None] - cam[:, None])  # (P, M)
        cand = (dist <= distance) & ~self.hidden[obj_of][None]
        cam_in = geo.inside(cam[:, None], self.lo[None], self.hi[None])  # (P, O)
        # Segments are at most `distance` long, so only boxes that near the camera can cut them.
        box_dist = geo.norm3(np.maximum(np.maximum(self.lo[None] - cam[:, None], cam[:, None] - self.hi[None]), 0))
        near_occ = (box_dist <= distance) & ~cam_in
        shrink = 0.005  # touching boxes (a mug on a shelf) must not occlude each other at the contact
        lo_s, hi_s = self.lo + shrink, self.hi - shrink
        clear_p, clear_m = [], []
        for p in range(P):
            m = np.flatnonzero(cand[p])
            occ = np.flatnonzero(near_occ[p])
            if len(m) and len(occ):
                b = q[m][:, None]
                hits = geo.segment_hits_box(cam[p], b, lo_s[occ], hi_s[occ])  # (C, occluders)
                ignore = self.excluded[obj_of[m]][:, occ] | geo.inside(b, self.lo[occ], self.hi[occ], 0.01)
                m = m[~np.any(hits & ~ignore, axis=1)]
            clear_p.append(np.full(len(m), p))
            clear_m.append(m)
        cp, cm = np.concatenate(clear_p).astype(int), np.concatenate(clear_m).astype(int)
        co = obj_of[cm]
        vis = np.zeros((P, NUM_ROT, NUM_HOR, O), bool)
        boxes = np.zeros((P, NUM_ROT, NUM_HOR, O, 4))
        for r, rot in enumerate(geo.ROTATIONS):
            for h, hor in enumerate(geo.HORIZONS):
                ok = geo.in_frustum(geo.to_camera(q[cm], cam[cp], rot, hor))
                vis[cp[ok], r, h, co[ok]] = True
                pp, oo = np.nonzero(vis[:, r, h])
                if len(pp):
                    boxes[pp, r, h, oo] = geo.project_boxes(self.lo[oo], self.hi[oo], cam[pp], rot, hor)
        return vis, boxes


def detections(vis, boxes, cls):
    """Per pose (flattened P*16): dense (poses, 101) visible flag and [xc, yc, area] (SPEC section 4)."""
    n = vis.shape[0] * POSES_PER_POSITION
    vis = vis.reshape(n, -1) & (cls >= 0)[None]
    boxes = boxes.reshape(n, -1, 4)
    pp, oo = np.nonzero(vis)
    c = cls[oo]
    b = boxes[pp, oo]
    V = len(VOCAB)
    count = np.zeros((n, V))
    sx, sy = np.zeros((n, V)), np.zeros((n, V))
    x1, y1 = np.full((n, V), np.inf), np.full((n, V), np.inf)
    x2, y2 = np.full((n, V), -np.inf), np.full((n, V), -np.inf)
    np.add.at(count, (pp, c), 1)
    np.add.at(sx, (pp, c), (b[:, 0] + b[:, 2]) / 2)
    np.add.at(sy, (pp, c), (b[:, 1] + b[:, 3]) / 2)
    np.minimum.at(x1, (pp, c), b[:, 0])
    np.minimum.at(y1, (pp, c), b[:, 1])
    np.maximum.at(x2, (pp, c), b[:, 2])
    np.maximum.at(y2, (pp, c), b[:, 3])
    seen = count > 0
    safe = np.maximum(count, 1)
    feat = np.stack([sx / safe / geo.FRAME, sy / safe / geo.FRAME,
                     np.where(seen, (x2 - x1) * (y2 - y1), 0) / geo.FRAME ** 2], -1)
    return seen, np.where(seen[..., None], feat, 0.0)


def compile_scene(scene: RawScene, detect_distance: float = geo.VISIBILITY_DISTANCE) -> dict:
    """One scene's arrays. Success is always the 1.5 m visibility test; the detections take detect_distance
    in its place (beyond the SPEC where it differs: docs/training.md, `detect_distance`)."""
    dropped = [o.object_id for o in scene.objects if corrupt_box(o)]
    scene = usable_objects(scene)
    positions, pos_stats = clean_positions(scene)
    g = SceneGeometry(scene)
    vis, boxes = g.visibility(positions)
    if detect_distance != geo.VISIBILITY_DISTANCE:
        seen, feat = detections(*g.visibility(positions, detect_distance), g.cls)
    else:
        seen, feat = detections(vis, boxes, g.cls)
    n = len(positions) * POSES_PER_POSITION
    vis_flat = vis.reshape(n, -1)
    slots = TARGETS_BY_ROOM[scene.room]
    goal = np.zeros((n, MAX_TARGETS_PER_ROOM), bool)
    success = np.zeros(n, np.int64)
    for k, t in enumerate(TARGETS):
        hit = (vis_flat & (g.target == k)[None]).any(1)
        success |= hit.astype(np.int64) << k
    for s, t in enumerate(slots):
        goal[:, s] = (success >> TARGET_INDEX[t]) & 1 == 1
    nxt = transitions(positions)
    L = shortest_paths(nxt, goal)
    present = np.zeros(MAX_TARGETS_PER_ROOM, bool)
    present[:len(slots)] = [bool((g.target == TARGET_INDEX[t]).any()) for t in slots]
    start = np.arange(n)[np.arange(n) % NUM_HOR == 0]
    return {"positions": positions, "next_pose": nxt, "seen": seen, "feat": feat, "success": success, "L": L,
            "present": present, "reachable": L[start].min(0) < UNREACHABLE, "pos_stats": pos_stats,
            "num_objects": len(scene.objects), "dropped_objects": dropped}


# --- the bank and its cache -----------------------------------------------------------------------------

def _source_hash() -> str:
    h = hashlib.sha256(COMPILER_VERSION.encode())
    here = Path(__file__).resolve().parent.parent
    for f in ("scenes/__init__.py", "geometry.py", "vocab.py", "ithor.py", "actions.py"):
        h.update((here / f).read_bytes())
    return h.hexdigest()


def cache_key(package: Path) -> str:
    h = hashlib.sha256(_source_hash().encode())
    h.update(package.read_bytes())
    return h.hexdigest()[:20]


def cache_dir() -> Path:
    base = os.environ.get("ZSON_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "zson_jax")
    return Path(base)


PARALLEL_FROM = 16  # scenes: fewer compile faster in this process than the worker processes start


def _spawn_safe() -> bool:
    """Whether spawned workers may import this process's main module: a spawned child runs the top level of
    the parent's main script, which in a user's script without a `__main__` guard would run its work again.
    So only for no main file (an interactive session, `python -c`, a notebook) or this package's and pytest's
    own modules."""
    main = sys.modules.get("__main__")
    if getattr(main, "__file__", None) is None:
        return True
    spec = getattr(main, "__spec__", None)
    return spec is not None and spec.name.split(".")[0] in ("zson_jax", "pytest")


def _compile_scenes(scenes: list[RawScene], detect_distance: float = geo.VISIBILITY_DISTANCE) -> list[dict]:
    """compile_scene over the scenes, in worker processes (one per core, at most 8) when there are enough of
    them; the same arrays either way (each scene is compiled alone)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    workers = min(cores, 8, len(scenes) // (PARALLEL_FROM // 2))
    if len(scenes) < PARALLEL_FROM or workers < 2 or not _spawn_safe():
        return [compile_scene(s, detect_distance) for s in scenes]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the caller may hold XLA's threads, which a forked child must not inherit
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(functools.partial(compile_scene, detect_distance=detect_distance), scenes,
                             chunksize=-(-len(scenes) // (2 * workers))))


def build_bank(raw: dict[str, RawScene], scenes=None, detect_distance: float = geo.VISIBILITY_DISTANCE):
    """Compile the scenes (default: all of `raw`, in its order) and pack them into one SceneBank (numpy) and a
    JSON-able info dict."""
    t0 = time.perf_counter()
    scenes = list(raw) if scenes is None else list(scenes)
    comp = _compile_scenes([raw[s] for s in scenes], detect_distance)
    K = max(int(c["seen"].sum(1).max()) for c in comp)
    offsets = np.cumsum([0] + [len(c["next_pose"]) for c in comp])
    N = int(offsets[-1])
    det_class = -np.ones((N, K), np.int32)
    det_feat = np.zeros((N, K, 3), np.float32)
    for c, off in zip(comp, offsets):
        pp, cc = np.nonzero(c["seen"])  # row-major: classes ascending within a pose
        rank = np.arange(len(pp)) - np.searchsorted(pp, pp)
        det_class[off + pp, rank] = cc
        det_feat[off + pp, rank] = c["feat"][pp, cc]
    target_id = -np.ones((len(scenes), MAX_TARGETS_PER_ROOM), np.int32)
    room = np.array([ROOM_TYPES.index(raw[s].room) for s in scenes], np.int32)
    for i, s in enumerate(scenes):
        ts = TARGETS_BY_ROOM[raw[s].room]
        target_id[i, :len(ts)] = [TARGET_INDEX[t] for t in ts]
    bank = SceneBank(
        next_pose=np.concatenate([c["next_pose"] + off for c, off in zip(comp, offsets)]).astype(np.int32),
        det_class=det_class, det_feat=det_feat,
        success=np.concatenate([c["success"] for c in comp]).astype(np.int32),
        L=np.concatenate([c["L"] for c in comp]).astype(np.int32),
        pose_offset=offsets[:-1].astype(np.int32),
        num_poses=np.diff(offsets).astype(np.int32),
        num_positions=np.array([len(c["positions"]) for c in comp], np.int32),
        room=room, is_train=np.array([raw[s].is_train for s in scenes]),
        target_ok=np.stack([c["present"] & c["reachable"] for c in comp]),
        target_id=target_id,
        positions=np.concatenate([c["positions"] for c in comp]).astype(np.float32),
    )
    info = {"scenes": list(scenes), "K": K, "detect_distance": detect_distance,
            "compile_seconds": round(time.perf_counter() - t0, 2),
            "present": [c["present"].tolist() for c in comp],
            "pos_stats": [c["pos_stats"] for c in comp], "num_objects": [c["num_objects"] for c in comp],
            "dropped_objects": {s: c["dropped_objects"] for s, c in zip(scenes, comp) if c["dropped_objects"]}}
    return bank, info


_FIELDS = [f for f in SceneBank.__dataclass_fields__]
_LOADED = Recent(4)  # (package, cache file and its stat) -> (bank, info): one read per process


def load_bank(package: str | Path | None = None, use_cache: bool = True, verbose: bool = False,
              detect_distance: float = geo.VISIBILITY_DISTANCE):
    """The bank of a scene package (default the packaged 120 iTHOR scenes), from the on-disk cache when its key
    matches, else compiled and cached; detections out to detect_distance metres (compile_scene).
    info["package"] names the package."""
    package = Path(package) if package else package_path()
    if not package.is_file():
        raise UserError(f"missing scene file {package}")
    key = cache_key(package)
    far = "" if detect_distance == geo.VISIBILITY_DISTANCE else f"-detect{detect_distance!r}"
    path = cache_dir() / f"bank-{key}{far}.npz"
    if not use_cache:
        return _compile_and_cache(package, key, None, verbose, detect_distance)
    memo = _LOADED.get(_memo_key(package, path))
    if memo is not None:  # a process that builds several experiments (a sweep, the tests) reads the file once
        return memo[0], dict(memo[1], package=str(package))
    bank, info = _load_or_compile(package, key, path, verbose, detect_distance)
    for f in _FIELDS:
        getattr(bank, f).flags.writeable = False  # shared by every experiment of the process: read-only
    if (mk := _memo_key(package, path)) is not None:
        _LOADED.put(mk, (bank, info))
    return bank, dict(info)


def _memo_key(package: Path, path: Path):
    try:
        st = path.stat()
    except OSError:
        return None
    return str(package.resolve()), str(path), st.st_mtime_ns, st.st_size


def _load_or_compile(package: Path, key: str, path: Path, verbose: bool, detect_distance: float):
    cached = _read_cache(path)
    if cached is not None:
        return cached[0], dict(cached[1], package=str(package))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        import fcntl

        fcntl.flock(lock, fcntl.LOCK_EX)  # processes starting together compile once; the others wait and read
        cached = _read_cache(path)
        if cached is not None:
            return cached[0], dict(cached[1], package=str(package))
        return _compile_and_cache(package, key, path, verbose, detect_distance)


def _read_cache(path: Path):
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return SceneBank(**{f: z[f] for f in _FIELDS}), json.loads(str(z["info"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # a damaged cache (a truncated file is no zip) is rebuilt


def _compile_and_cache(package: Path, key: str, path: Path | None, verbose: bool, detect_distance: float):
    raw = read_package(package)
    if verbose:
        print(f"compiling {len(raw)} scenes (cache key {key}) ...", file=sys.stderr)
    bank, info = build_bank(raw, detect_distance=detect_distance)
    if path is not None:
        tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
        np.savez(tmp, info=json.dumps(info), **{f: getattr(bank, f) for f in _FIELDS})
        os.replace(tmp, path)  # atomic: a killed compile never leaves a half-written cache
    return bank, dict(info, package=str(package))


def scene_index(name: str) -> int:
    if name not in ALL_SCENES:
        raise UserError(f"unknown scene {name!r}" + closest(name, ALL_SCENES))
    return ALL_SCENES.index(name)


def bank_bytes(bank: SceneBank) -> int:
    return int(sum(getattr(bank, f).nbytes for f in _FIELDS))


# --- inspection CLI -------------------------------------------------------------------------------------

def summary(bank: SceneBank, info: dict) -> dict:
    names = info["scenes"]
    sb = {f: np.asarray(getattr(bank, f)) for f in _FIELDS}
    det_count = (sb["det_class"] >= 0).sum(1)
    per_room = {}
    for r, room in enumerate(ROOM_TYPES):
        idx = [i for i in range(len(names)) if sb["room"][i] == r]
        if not idx:  # an imported scene set may lack a room type
            continue
        npos = sb["num_positions"][idx]
        vc = np.concatenate([det_count[sb["pose_offset"][i]:sb["pose_offset"][i] + sb["num_poses"][i]] for i in idx])
        per_room[room] = {"scenes": len(idx),
                          "positions": {"min": int(npos.min()), "mean": round(float(npos.mean()), 1),
                                        "max": int(npos.max())},
                          "poses_mean": round(float(sb["num_poses"][idx].mean()), 1),
                          "objects_mean": round(float(np.mean([info["num_objects"][i] for i in idx])), 1),
                          "visible_classes_per_pose_mean": round(float(vc.mean()), 3)}
    targets = {}
    for t in TARGETS:
        rows = []
        for i in range(len(names)):
            slots = list(sb["target_id"][i])
            if TARGET_INDEX[t] in slots:
                rows.append((i, slots.index(TARGET_INDEX[t])))
        present = [(i, s) for i, s in rows if info["present"][i][s]]
        ok = [(i, s) for i, s in present if sb["target_ok"][i, s]]
        Ls = [sb["L"][sb["pose_offset"][i]:sb["pose_offset"][i] + sb["num_poses"][i]:NUM_HOR, s] for i, s in ok]
        targets[t] = {"scenes_present": len(present), "scenes_success_reachable": len(ok),
                      "L_mean": round(float(np.concatenate(Ls).mean()), 2) if Ls else None}
    return {"scenes": len(names), "train_scenes": int(sb["is_train"].sum()),
            "test_scenes": int((~sb["is_train"]).sum()), "K": info["K"], "per_room": per_room, "targets": targets,
            "compile_seconds": info["compile_seconds"], "bank_bytes": bank_bytes(bank)}


def find_pose(positions: np.ndarray, x: float, z: float, rotation: float, horizon: float) -> tuple[int, int, int]:
    cell = np.round(positions / GRID).astype(int)
    hit = np.flatnonzero((cell[:, 0] == round(x / GRID)) & (cell[:, 1] == round(z / GRID)))
    if abs(x / GRID - round(x / GRID)) > 1e-3 or abs(z / GRID - round(z / GRID)) > 1e-3 or not len(hit):
        raise UserError(f"pose x={x} z={z} is not a position of the pose graph (reachable points on the {GRID} m "
                        f"grid; see `show SCENE` for the map)")
    if rotation % 45 or not 0 <= rotation < 360:
        raise UserError(f"rotation {rotation} is not one of 0, 45, ..., 315")
    if horizon not in (0, 30):
        raise UserError(f"horizon {horizon} is not 0 or 30")
    return int(hit[0]), int(rotation // 45), int(horizon // 30)


def visible_objects(raw: RawScene, x, z, rotation, horizon) -> list[dict]:
    raw = usable_objects(raw)
    positions, _ = clean_positions(raw)
    pos, r, h = find_pose(positions, x, z, rotation, horizon)
    g = SceneGeometry(raw)
    vis, boxes = g.visibility(positions[pos:pos + 1])
    cam = np.array([positions[pos, 0], geo.EYE_HEIGHT, positions[pos, 1]])
    out = []
    for o in np.flatnonzero(vis[0, r, h]):
        ob = g.objects[o]
        c = g.cls[o]
        closest_pt = np.clip(cam, ob.lo, ob.hi)
        out.append({"objectId": ob.object_id, "objectType": ob.object_type,
                    "vocab_class": VOCAB[c] if c >= 0 else None,
                    "box": [round(float(v), 1) for v in boxes[0, r, h, o]],
                    "distance": round(float(np.linalg.norm(closest_pt - cam)), 3)})
    return out
