"""Camera, projection and the ground-truth visibility test (SPEC section 4), vectorised in numpy.

Conventions (AI2-THOR's): y is up, the floor top is y = 0; rotation 0 faces +z and 90 faces +x;
horizon 30 looks 30 degrees down. The frame is 300 x 300 pixels with a 90 degree field of view both
ways (square frame), so the focal length is 150 px.

The visibility test, exactly: an object is visible from a pose when at least one of its sample points
(a 4 x 4 x 4 grid spanning its axis-aligned box, at fractions 0.02, 0.35, 0.65, 0.98 of each side)
1. lies inside the view frustum (in front of the camera, |x| <= z and |y| <= z in camera coordinates),
2. lies within VISIBILITY_DISTANCE = 1.5 m of the camera (AI2-THOR's visibilityDistance), and
3. is joined to the camera by a segment that crosses no other object's box (occluders are all objects
   but the Floor and the types in NON_OCCLUDING: glass, and the CounterTop, a 2 cm slab whose box spans a
   whole L- or U-shaped counter, sink holes included; the object itself, its chain of parent receptacles,
   and any box that contains the sample point or the camera do not count as occluders),
and the object is not inside a closed receptacle (a receptacle in its parent chain that is openable and
closed, whose box holds the object's centre; the Toilet is exempt: its open/closed state is the seat lid,
and what it "holds" stands on its tank).
"""

from __future__ import annotations

import numpy as np

FRAME = 300  # pixels
FOCAL = FRAME / 2  # 90 degree horizontal field of view: tan(45 deg) = 1
VISIBILITY_DISTANCE = 1.5  # metres, AI2-THOR's default visibilityDistance
# The camera of AI2-THOR's default (iTHOR) agent: agent_y 0.901 (AllenAct's episodes) + 0.675 camera offset.
EYE_HEIGHT = 1.576
ROTATIONS = np.arange(8) * 45.0  # degrees
HORIZONS = np.array([0.0, 30.0])  # degrees down
SAMPLE_FRACTIONS = np.array([0.02, 0.35, 0.65, 0.98])
NON_OCCLUDING = frozenset({"ShowerGlass", "ShowerDoor", "Window", "CounterTop"})
NO_ENCLOSURE = frozenset({"Toilet"})
NEAR = 1e-3  # metres; the near plane used when clipping boxes that cross the camera plane


def camera_axes(rotation_deg, horizon_deg):
    """(right, up, forward) unit vectors, each (..., 3), for a heading and a downward tilt."""
    th, h = np.deg2rad(rotation_deg), np.deg2rad(horizon_deg)
    th, h = np.broadcast_arrays(np.asarray(th, float), np.asarray(h, float))
    zero, one = np.zeros_like(th), np.ones_like(th)
    f = np.stack([np.sin(th), zero, np.cos(th)], -1)
    up = np.stack([zero, one, zero], -1)
    right = np.stack([np.cos(th), zero, -np.sin(th)], -1)
    fwd = np.cos(h)[..., None] * f - np.sin(h)[..., None] * up
    upc = np.sin(h)[..., None] * f + np.cos(h)[..., None] * up
    return right, upc, fwd


def to_camera(points, cam, rotation_deg, horizon_deg):
    """World points (..., 3) -> camera coordinates (x right, y up, z forward)."""
    right, up, fwd = camera_axes(rotation_deg, horizon_deg)
    d = points - cam
    return np.stack([_dot3(d, right), _dot3(d, up), _dot3(d, fwd)], -1)


def _dot3(a, b):
    """(a * b).sum(-1) over a last axis of 3, bit for bit (numpy sums 3 terms in order), without the slow
    reduction over a tiny axis (the scene compile's hot spot)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm3(x):
    """np.linalg.norm(x, axis=-1) over a last axis of 3, bit for bit."""
    return np.sqrt(_dot3(x, x))


def project(pc):
    """Camera coordinates (..., 3) with z > 0 -> pixel (u, v), v pointing down."""
    return FOCAL * (1 + pc[..., 0] / pc[..., 2]), FOCAL * (1 - pc[..., 1] / pc[..., 2])


def in_frustum(pc):
    z = pc[..., 2]
    return (z > 0) & (np.abs(pc[..., 0]) <= z) & (np.abs(pc[..., 1]) <= z)


def box_samples(lo, hi):
    """(O, 3) box corners -> (O, 64, 3) sample points."""
    f = SAMPLE_FRACTIONS
    g = np.stack(np.meshgrid(f, f, f, indexing="ij"), -1).reshape(-1, 3)
    return lo[:, None, :] + g[None] * (hi - lo)[:, None, :]


def segment_hits_box(a, b, lo, hi, eps=1e-9):
    """Whether segments a->b (..., 3) cross the open boxes (lo, hi) (..., 3), broadcast, slab method."""
    tmin = tmax = None
    for k in range(3):  # per axis rather than reductions over a last axis of 3 (several times faster)
        ak = a[..., k]
        d = b[..., k] - ak
        d = np.where(np.abs(d) < eps, eps, d)
        t1, t2 = (lo[..., k] - ak) / d, (hi[..., k] - ak) / d
        lo_t, hi_t = np.minimum(t1, t2), np.maximum(t1, t2)
        tmin = lo_t if tmin is None else np.maximum(tmin, lo_t)
        tmax = hi_t if tmax is None else np.minimum(tmax, hi_t)
    return (tmax > np.maximum(tmin, 0.0)) & (tmin < 1.0)


def inside(p, lo, hi, margin=0.0):
    out = None
    for k in range(3):
        pk = p[..., k]
        ok = (pk > lo[..., k] - margin) & (pk < hi[..., k] + margin)
        out = ok if out is None else out & ok
    return out


BOX_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                      if np.abs(BOX_CORNERS[a] - BOX_CORNERS[b]).sum() == 1])


def project_boxes(lo, hi, cam, rotation_deg, horizon_deg):
    """2-D boxes [x1, y1, x2, y2] (..., 4) of 3-D boxes, the box first clipped to the near plane, then the
    projection clipped to the frame. Inputs broadcast over leading dims; a box entirely behind the camera
    gives a degenerate all-zero box."""
    corners = lo[..., None, :] + BOX_CORNERS * (hi - lo)[..., None, :]  # (..., 8, 3)
    pc = to_camera(corners, cam[..., None, :], np.asarray(rotation_deg)[..., None],
                   np.asarray(horizon_deg)[..., None])
    a, b = pc[..., BOX_EDGES[:, 0], :], pc[..., BOX_EDGES[:, 1], :]  # (..., 12, 3)
    za, zb = a[..., 2:3], b[..., 2:3]
    cross = (za - NEAR) * (zb - NEAR) < 0
    t = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
    mid = a + t * (b - a)
    pts = np.concatenate([pc, mid], axis=-2)  # (..., 20, 3)
    ok = np.concatenate([pc[..., 2] >= NEAR, cross[..., 0]], axis=-1)
    z = np.where(ok, np.maximum(pts[..., 2], NEAR), 1.0)
    u = FOCAL * (1 + pts[..., 0] / z)
    v = FOCAL * (1 - pts[..., 1] / z)
    big = 1e9
    x1 = np.where(ok, u, big).min(-1)
    x2 = np.where(ok, u, -big).max(-1)
    y1 = np.where(ok, v, big).min(-1)
    y2 = np.where(ok, v, -big).max(-1)
    box = np.clip(np.stack([x1, y1, x2, y2], -1), 0, FRAME)
    return np.where(ok.any(-1)[..., None], box, 0.0)
