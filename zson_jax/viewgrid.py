"""View grids for ZS-Baseline: per pose, a 7 x 7 egocentric grid of the frame whose cells hold what the ray
through the cell's centre meets first, and how far away (SPEC section 7; docs/training.md says why).

The released ZS-Baseline reads a ResNet-18 7 x 7 x 512 feature map of the rendered frame. No renderer is at hand,
so the grid is made from the scene's own 3-D boxes: each cell's token is
- WALL where the ray leaves the room's floor rectangle before meeting anything (walls and ceiling are not
  objects in the metadata), depth = where it leaves;
- FLOOR where it meets the floor plane (y = 0) first;
- OTHER for an object whose type is not in the 101-class vocabulary, FIRST_CLASS + c for vocabulary class c;
and the depth is the distance in metres along the ray. Objects inside a closed receptacle are not seen; the
box of an object that holds the camera does not count; where the ray meets a receptacle and an object inside
it (a mug in an open cabinet, a sink basin in a sink), the object inside is taken, as an image shows it.
Unlike the detection rows, nothing is removed for unseen classes (a camera image cannot hide them) and there is
no 1.5 m limit. The grids are built once per machine (about a minute on 2 cores) and cached beside the bank.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from zson_jax import geometry as geo
from zson_jax.ithor import RawScene, package_path, read_package
from zson_jax.scenes import SceneGeometry, cache_dir, cache_key, clean_positions, usable_objects
from zson_jax.vocab import VOCAB

CELLS = 7  # the grid is CELLS x CELLS, as ResNet-18's last feature map of a 224-300 px frame
WALL, FLOOR, OTHER, FIRST_CLASS = 0, 1, 2, 3
NUM_TOKENS = FIRST_CLASS + len(VOCAB)
GRID_VERSION = "1"


def cell_rays() -> np.ndarray:
    """(CELLS * CELLS, 3) camera-frame directions (x right, y up, z forward) through the cells' centres,
    row-major from the top-left cell, unit length."""
    c = (np.arange(CELLS) + 0.5) * geo.FRAME / CELLS
    v, u = np.meshgrid(c, c, indexing="ij")
    d = np.stack([u / geo.FOCAL - 1, 1 - v / geo.FOCAL, np.ones_like(u)], -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def scene_grids(scene: RawScene, positions: np.ndarray | None = None, chunk: int = 24):
    """(tokens uint8, depth float16), each (P * 16, CELLS * CELLS), in the bank's pose order."""
    scene = usable_objects(scene)
    if positions is None:
        positions, _ = clean_positions(scene)
    g = SceneGeometry(scene)
    token_of = np.where(g.cls >= 0, FIRST_CLASS + g.cls, OTHER).astype(np.uint8)
    rays = cell_rays()
    # (8, 2) rotation-major: a position's poses in the bank's order (scenes.pose_index)
    rot, hor = np.meshgrid(geo.ROTATIONS, geo.HORIZONS, indexing="ij")
    right, up, fwd = geo.camera_axes(rot.ravel(), hor.ravel())  # (16, 3) each
    dirs = (rays[None, :, 0:1] * right[:, None] + rays[None, :, 1:2] * up[:, None]
            + rays[None, :, 2:3] * fwd[:, None]).reshape(-1, 3)  # (16 * 49, 3) world directions
    dirs = np.where(np.abs(dirs) < 1e-9, 1e-9, dirs)
    lo, hi = g.lo.astype(np.float32), g.hi.astype(np.float32)
    dirs = dirs.astype(np.float32)
    anc = g.ancestors.astype(np.float32)
    toks, deps = [], []
    for s in range(0, len(positions), chunk):
        pos = positions[s:s + chunk]
        cam = np.stack([pos[:, 0], np.full(len(pos), geo.EYE_HEIGHT), pos[:, 1]], -1).astype(np.float32)
        o = np.repeat(cam, len(dirs), 0)  # (R, 3) ray origins, R = p * 784
        d = np.tile(dirs, (len(pos), 1))
        inv = 1.0 / d
        t_in = t_out = None
        for k in range(3):  # the slab test axis by axis on (R, O) arrays: a reduction over a size-3 axis is slow
            a = (lo[None, :, k] - o[:, k, None]) * inv[:, k, None]
            b = (hi[None, :, k] - o[:, k, None]) * inv[:, k, None]
            mn, mx = np.minimum(a, b), np.maximum(a, b)
            t_in = mn if t_in is None else np.maximum(t_in, mn)
            t_out = mx if t_out is None else np.minimum(t_out, mx)
        inside = t_in < 0  # the camera is in the box (or the box is behind): it does not count
        hit = (t_out > np.maximum(t_in, 0.0)) & ~inside & ~g.hidden[None]
        # A receptacle gives way to a hit object inside it (its chain of parents).
        hit &= (hit.astype(np.float32) @ anc) == 0
        t_obj = np.where(hit, t_in, np.inf)
        first = t_obj.argmin(-1)
        t_first = t_obj[np.arange(len(o)), first]
        t_floor = np.where(d[:, 1] < 0, -o[:, 1] / d[:, 1], np.inf)  # the floor top is y = 0
        # Where the ray leaves the room's floor rectangle (x, z).
        tx = np.maximum((scene.floor_lo[0] - o[:, 0]) / d[:, 0], (scene.floor_hi[0] - o[:, 0]) / d[:, 0])
        tz = np.maximum((scene.floor_lo[2] - o[:, 2]) / d[:, 2], (scene.floor_hi[2] - o[:, 2]) / d[:, 2])
        t_wall = np.maximum(np.minimum(tx, tz), 0.0)
        tok = np.where(t_first <= np.minimum(t_floor, t_wall), token_of[first] if len(token_of) else OTHER,
                       np.where(t_floor <= t_wall, FLOOR, WALL)).astype(np.uint8)
        dep = np.minimum(np.minimum(t_first, t_floor), t_wall)
        toks.append(tok.reshape(-1, CELLS * CELLS))
        deps.append(dep.reshape(-1, CELLS * CELLS).astype(np.float16))
    return np.concatenate(toks), np.concatenate(deps)


def _key(package: Path) -> str:
    h = hashlib.sha256((GRID_VERSION + cache_key(package)).encode())
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()[:20]


def load_grids(package: str | Path | None = None, verbose: bool = True):
    """(tokens (N, 49) uint8, depth (N, 49) float16) for every pose of a scene file's bank, from the cache when
    its key matches (the scene file, the compiler's and this module's source), else built and cached."""
    package = Path(package) if package else package_path()
    path = cache_dir() / f"viewgrid-{_key(package)}.npz"
    cached = _read(path)
    if cached is not None:
        return cached
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        import fcntl

        fcntl.flock(lock, fcntl.LOCK_EX)  # processes starting together build once; the others wait and read
        cached = _read(path)
        return cached if cached is not None else _build(package, path, verbose)


def _read(path: Path):
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["tokens"], z["depth"]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # a damaged cache is rebuilt


def _build(package: Path, path: Path, verbose: bool):
    raw = read_package(package)
    t0 = time.perf_counter()
    if verbose:
        print(f"building the ZS-Baseline view grids of {len(raw)} scenes (once per scene file) ...",
              file=sys.stderr)
    parts = [scene_grids(raw[s]) for s in raw]  # the bank's scene order
    tokens = np.concatenate([p[0] for p in parts])
    depth = np.concatenate([p[1] for p in parts])
    if verbose:
        print(f"view grids built in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, tokens=tokens, depth=depth)
    os.replace(tmp, path)  # atomic: a killed build never leaves a half-written cache
    return tokens, depth


def check_pose_order(tokens: np.ndarray, num_poses: np.ndarray) -> None:
    """The grids must cover the bank's poses one for one (a bank compiled from another scene set would not)."""
    if len(tokens) != int(np.sum(num_poses)):
        raise RuntimeError(f"view grids cover {len(tokens)} poses, the bank {int(np.sum(num_poses))}")

