"""Projection and the visibility test on hand-made scenes, each case worked by hand."""

import numpy as np
import pytest

from conftest import make_scene, obj
from zson_jax import geometry as geo
from zson_jax.scenes import SceneGeometry

EYE = geo.EYE_HEIGHT


def visible(objects, rot=0, hor=0, at=(0.0, 0.0)):
    g = SceneGeometry(make_scene(objects, [at]))
    vis, boxes = g.visibility(np.array([at]))
    r, h = int(rot // 45), int(hor // 30)
    return {o.object_id for o, v in zip(g.objects, vis[0, r, h]) if v}, boxes[0, r, h]


def test_projection_of_a_known_box():
    # A 0.2 m cube centred on the optical axis, near face 1 m ahead: the near face spans x, y in
    # [-0.1, 0.1] at z = 1, so u, v = 150 * (1 +- 0.1) = 135 .. 165 (the far face projects inside it).
    lo, hi = np.array([-0.1, EYE - 0.1, 1.0]), np.array([0.1, EYE + 0.1, 1.2])
    box = geo.project_boxes(lo, hi, np.array([0.0, EYE, 0.0]), 0.0, 0.0)
    np.testing.assert_allclose(box, [135, 135, 165, 165], atol=1e-9)
    # Facing +x (rotation 90), +z is to the left. A cube at depth x = 1..1.2, z = 0.2..0.4: its leftmost
    # point is z = 0.4 at depth 1 (u = 150 * (1 - 0.4) = 90), its rightmost z = 0.2 at depth 1.2
    # (u = 150 * (1 - 0.2 / 1.2) = 125); vertically the near face spans 135 .. 165.
    box = geo.project_boxes(np.array([1.0, EYE - 0.1, 0.2]), np.array([1.2, EYE + 0.1, 0.4]),
                            np.array([0.0, EYE, 0.0]), 90.0, 0.0)
    np.testing.assert_allclose(box, [90, 135, 125, 165], atol=1e-9)
    # Looking down 30 degrees, a point on the horizontal axis rises to v = 150 * (1 - tan 30).
    pc = geo.to_camera(np.array([0.0, EYE, 1.0]), np.zeros(3) + [0, EYE, 0], 0.0, 30.0)
    assert geo.project(pc)[1] == pytest.approx(150 * (1 - np.tan(np.deg2rad(30))))


def test_box_crossing_the_camera_plane_is_clipped():
    # A bar to the right that reaches behind the camera: its front end (z = 1, x = 0.5) projects to
    # u = 225; near the camera plane it runs off the right and the top and bottom of the frame.
    box = geo.project_boxes(np.array([0.5, EYE - 0.1, -1.0]), np.array([1.0, EYE + 0.1, 1.0]),
                            np.array([0.0, EYE, 0.0]), 0, 0)
    np.testing.assert_allclose(box, [225, 0, 300, 300], atol=1e-9)


def test_distance_limit():
    near = obj("A", "Apple", [-0.05, EYE - 0.05, 1.40], [0.05, EYE + 0.05, 1.45])
    far = obj("B", "Apple", [-0.05, EYE - 0.05, 1.55], [0.05, EYE + 0.05, 1.60])
    vis, _ = visible([near, far])
    assert vis == {"A"}
    side = obj("C", "Apple", [0.20, EYE - 0.05, 1.55], [0.30, EYE + 0.05, 1.60])  # B is behind A
    g = SceneGeometry(make_scene([near, far, side], [(0.0, 0.0)]))
    wide = g.visibility(np.array([(0.0, 0.0)]), distance=1.7)[0][0, 0, 0]
    assert {o.object_id for o, v in zip(g.objects, wide) if v} == {"A", "C"}
    assert visible([near, far, side])[0] == {"A"}


def test_detect_distance_widens_the_detections_and_leaves_success_at_1_5_m():
    """compile_scene: a Toaster 2 m ahead and a Mug 1 m ahead of the pose (0, 0) facing +z. At the SPEC's 1.5 m
    the Mug alone is detected; out to 3 m the Toaster's row joins it (its box projected as for a near object),
    and success, the target's own 1.5 m test, stays false there; a wall between them hides the Toaster again."""
    from zson_jax.scenes import compile_scene
    from zson_jax.vocab import TARGET_INDEX, VOCAB

    toaster = obj("T", "Toaster", [-0.1, EYE - 0.1, 2.0], [0.1, EYE + 0.1, 2.2])
    mug = obj("M", "Mug", [0.3, EYE - 0.05, 1.0], [0.4, EYE + 0.05, 1.1])
    points = [(0.0, 0.0), (0.0, 0.25)]
    pose = 0  # position 0, rotation 0, horizon 0
    t, m = VOCAB.index("Toaster"), VOCAB.index("Mug")
    near, far = (compile_scene(make_scene([toaster, mug], points), d) for d in (1.5, 3.0))
    assert near["seen"][pose, m] and not near["seen"][pose, t]
    assert far["seen"][pose, m] and far["seen"][pose, t]
    np.testing.assert_array_equal(far["feat"][pose, m], near["feat"][pose, m])
    # the Toaster's centre projects to the frame's centre column; its 0.2 m square face at 2 m spans 15 px
    np.testing.assert_allclose(far["feat"][pose, t], [0.5, 0.5, 15 ** 2 / 300 ** 2], atol=1e-9)
    for key in ("success", "L", "next_pose", "present", "reachable"):
        np.testing.assert_array_equal(far[key], near[key])
    assert not (far["success"][pose] >> TARGET_INDEX["Toaster"]) & 1
    assert (far["seen"] >= near["seen"]).all() and far["seen"].sum() > near["seen"].sum()
    wall = obj("W", "Painting", [-1.0, 0.0, 1.6], [1.0, 2.5, 1.7])
    walled = compile_scene(make_scene([toaster, mug, wall], points), 3.0)
    assert walled["seen"][pose, m] and not walled["seen"][pose, t]


def test_field_of_view_limit():
    # 40 degrees right of the axis is inside the 45 degree half-angle; 50 degrees is outside.
    ids = []
    for name, deg in (("in", 40), ("out", 50)):
        x, z = np.sin(np.deg2rad(deg)), np.cos(np.deg2rad(deg))
        ids.append(obj(name, "Apple", [x - 0.01, EYE - 0.01, z - 0.01], [x + 0.01, EYE + 0.01, z + 0.01]))
    assert visible(ids)[0] == {"in"}
    assert visible(ids, rot=180)[0] == set()  # behind the camera
    # A low object: below the frame at horizon 0, inside it at horizon 30.
    low = obj("low", "Apple", [-0.05, 0.55, 0.75], [0.05, 0.60, 0.80])  # 50-55 degrees below the horizon
    assert visible([low], hor=0)[0] == set() and visible([low], hor=30)[0] == {"low"}


def test_occlusion_by_a_box_in_between():
    target = obj("T", "Apple", [-0.05, EYE - 0.05, 1.20], [0.05, EYE + 0.05, 1.30])
    wall = obj("W", "Fridge", [-0.5, 0.0, 0.6], [0.5, 2.0, 0.7])
    glass = obj("G", "ShowerGlass", [-0.5, 0.0, 0.6], [0.5, 2.0, 0.7])
    side = obj("S", "Fridge", [0.5, 0.0, 0.6], [1.0, 2.0, 0.7])  # beside the line of sight
    assert visible([target, wall])[0] == {"W"}
    assert visible([target, glass])[0] == {"T", "G"}  # glass is seen but does not occlude
    assert visible([target, side])[0] == {"T", "S"}


def test_containment_in_closed_receptacle():
    cab_lo, cab_hi = [-0.3, EYE - 0.3, 0.8], [0.3, EYE + 0.3, 1.2]
    for is_open, expect in ((False, {"C"}), (True, {"C", "M"})):
        cabinet = obj("C", "Cabinet", cab_lo, cab_hi, openable=True, is_open=is_open)
        mug = obj("M", "Mug", [-0.05, EYE - 0.05, 0.95], [0.05, EYE + 0.05, 1.05], parents=["C"])
        assert visible([cabinet, mug])[0] == expect
    # the Toilet's "closed" lid does not hide what stands on its tank
    toilet = obj("C", "Toilet", cab_lo, cab_hi, openable=True, is_open=False)
    soap = obj("M", "SoapBar", [-0.05, EYE - 0.05, 0.95], [0.05, EYE + 0.05, 1.05], parents=["C"])
    assert visible([toilet, soap])[0] == {"C", "M"}


def test_segment_box_slab_test_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-2, 2, (500, 3)), rng.uniform(-2, 2, (500, 3))
    lo = rng.uniform(-1, 0, (500, 3))
    hi = lo + rng.uniform(0.1, 1, (500, 3))
    hit = geo.segment_hits_box(a, b, lo, hi)
    t = np.linspace(0, 1, 4001)[None, :, None]
    pts = a[:, None] + t * (b - a)[:, None]
    brute = geo.inside(pts, lo[:, None], hi[:, None]).any(1)
    assert (hit != brute).sum() <= 2  # sampling can miss a corner graze
    assert hit.sum() > 10 and (~hit).sum() > 10
