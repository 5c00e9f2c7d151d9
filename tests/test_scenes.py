import json
import sys

import networkx as nx
import numpy as np
import pytest

from conftest import make_scene, obj
from zson_jax.errors import UserError
from zson_jax.ithor import check_grid, parse_objects
from zson_jax.scenes import (UNREACHABLE, clean_positions, detections, pose_index, shortest_paths,
                             summary, transitions)
from zson_jax.vocab import TARGETS, TRAIN_SCENES, VOCAB_INDEX

MOVE, LEFT, RIGHT, UP, DOWN, DONE = range(6)


def test_moves_rotations_looks():
    # An L of positions: (0,0) (0.25,0) (0.25,0.25)
    pos = np.array([[0.0, 0.0], [0.25, 0.0], [0.25, 0.25]])
    nxt = transitions(pos)
    p = lambda i, r, h: pose_index(i, r, h)  # noqa: E731
    assert nxt[p(0, 2, 0), MOVE] == p(1, 2, 0)  # rotation 90 faces +x
    assert nxt[p(0, 1, 0), MOVE] == p(2, 1, 0)  # rotation 45: x and z both change by 0.25
    assert nxt[p(0, 0, 0), MOVE] == p(0, 0, 0)  # +z of (0, 0) is not reachable: blocked, pose unchanged
    assert nxt[p(1, 0, 1), MOVE] == p(2, 0, 1)  # moving keeps the horizon
    assert nxt[p(2, 5, 0), MOVE] == p(0, 5, 0)  # rotation 225 moves by (-0.25, -0.25)
    assert nxt[p(0, 0, 0), LEFT] == p(0, 7, 0) and nxt[p(0, 7, 0), RIGHT] == p(0, 0, 0)
    assert nxt[p(0, 3, 0), UP] == p(0, 3, 0)  # already at horizon 0
    assert nxt[p(0, 3, 0), DOWN] == p(0, 3, 1) and nxt[p(0, 3, 1), DOWN] == p(0, 3, 1)
    assert nxt[p(0, 3, 1), UP] == p(0, 3, 0)
    assert (nxt[:, DONE] == np.arange(len(nxt))).all()


def test_shortest_paths_against_networkx():
    rng = np.random.default_rng(0)
    cells = np.array([(x, z) for x in range(6) for z in range(5) if rng.random() < 0.8]) * 0.25
    nxt = transitions(cells)
    goal = np.zeros((len(nxt), 2), bool)
    goal[rng.choice(len(nxt), 3), 0] = True
    L = shortest_paths(nxt, goal)
    g = nx.DiGraph([(i, int(j)) for i in range(len(nxt)) for j in nxt[i]])
    d = nx.multi_source_dijkstra_path_length(g.reverse(), set(np.flatnonzero(goal[:, 0]).tolist()))
    for i in range(len(nxt)):
        assert L[i, 0] == (d[i] + 1 if i in d else UNREACHABLE)
    assert (L[:, 1] == UNREACHABLE).all()  # no goal at all


def test_position_cleaning():
    pts = [[0, 0], [0.25, 0], [0.5, 0], [2.0, 2.0], [0.25, 0.25]]
    sofa = obj("S", "Sofa", [0.4, 0.0, -0.1], [0.6, 0.8, 0.1])  # stands on the floor over (0.5, 0)
    shelf = obj("H", "Shelf", [-0.1, 1.0, -0.1], [0.1, 1.2, 0.1])  # hangs above (0, 0): no obstacle
    kept, stats = clean_positions(make_scene([sofa, shelf], pts))
    np.testing.assert_allclose(kept, [[0, 0], [0.25, 0], [0.25, 0.25]])
    assert stats == {"raw": 5, "off_floor": 0, "in_obstacle": 1, "outside_component": 1, "kept": 3}


def test_detection_rows_aggregate_instances():
    vis = np.zeros((1, 8, 2, 3), bool)
    vis[0, 0, 0] = [True, True, True]
    boxes = np.zeros((1, 8, 2, 3, 4))
    boxes[0, 0, 0] = [[0, 0, 30, 60], [60, 30, 90, 90], [0, 0, 300, 300]]
    cls = np.array([VOCAB_INDEX["Mug"], VOCAB_INDEX["Mug"], -1])  # the third is not in the vocabulary
    seen, feat = detections(vis, boxes, cls)
    assert seen[0].sum() == 1 and seen[0, VOCAB_INDEX["Mug"]]
    # xc = mean(15, 75) / 300, yc = mean(30, 60) / 300, area of the union box 90 x 90 / 300^2
    np.testing.assert_allclose(feat[0, VOCAB_INDEX["Mug"]], [0.15, 0.15, 0.09])
    assert not seen[1:].any()


def test_real_bank_summary(bank):
    b, info = bank
    s = summary(b, info)
    assert s["scenes"] == 120 and s["train_scenes"] == 80 and s["test_scenes"] == 40
    assert set(s["targets"]) == set(TARGETS)
    for t, v in s["targets"].items():
        assert v["scenes_present"] >= 18, t
        assert v["scenes_success_reachable"] >= 0.7 * v["scenes_present"], t
    assert sum(v["scenes_success_reachable"] for v in s["targets"].values()) >= 0.9 * sum(
        v["scenes_present"] for v in s["targets"].values())
    # structural checks of the packed arrays
    N = int(b.num_poses.sum())
    assert b.next_pose.shape == (N, 6) and b.det_class.shape == (N, info["K"])
    for sc in range(120):
        lo, n = b.pose_offset[sc], b.num_poses[sc]
        assert (b.next_pose[lo:lo + n] >= lo).all() and (b.next_pose[lo:lo + n] < lo + n).all()
    assert ((b.det_class >= 0) | (b.det_feat == 0).all(-1)).all()
    f = b.det_feat[b.det_class >= 0]
    assert (f >= 0).all() and (f <= 1).all() and (f[:, 2] > 0).all()
    # classes sorted within a pose, pads last
    dc = np.where(b.det_class < 0, 999, b.det_class)
    assert (np.sort(dc, axis=1) == dc).all()
    # L = 1 exactly at success poses of a present target
    sc = 0
    lo, n = b.pose_offset[sc], b.num_poses[sc]
    for slot in range(6):
        t = b.target_id[sc, slot]
        succ = (b.success[lo:lo + n] >> t) & 1 == 1
        assert ((b.L[lo:lo + n, slot] == 1) == succ).all()
    assert b.is_train.sum() == len(TRAIN_SCENES)


def run_cli(*args):
    from test_cli import call  # in this process: the bank is read once

    return call("zson_jax.scenes.__main__", *args)


def test_cli_visible_and_bad_input(tmp_path):
    r = run_cli("visible", "FloorPlan1", "-1.0", "0.5", "270", "30", "--json")
    assert r.returncode == 0, r.stderr
    objs = json.loads(r.stdout)
    types = {o["objectType"] for o in objs}
    assert {"Fridge", "Toaster", "CoffeeMachine"} <= types
    assert all(0 <= v <= 300 for o in objs for v in o["box"]) and all(o["distance"] <= 1.5 for o in objs)
    for args, msg in ((("visible", "FloorPlan1", "9", "9", "0", "0"), "not a position of the pose graph"),
                      (("visible", "FloorPlan1", "-1.0", "0.5", "20", "0"), "rotation 20"),
                      (("visible", "FloorPlan999", "0", "0", "0", "0"), "unknown scene 'FloorPlan999'")):
        r = run_cli(*args)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    out = tmp_path / "fp.png"
    r = run_cli("show", "FloorPlan201", "--out", str(out))
    assert r.returncode == 0 and out.stat().st_size > 10000


def test_malformed_inputs():
    with pytest.raises(UserError, match="lacks objectId"):
        parse_objects([{"objectType": "Mug"}], "x.json")
    with pytest.raises(UserError, match="no Floor"):
        parse_objects([{"objectId": "a", "objectType": "Mug", "axisAlignedBoundingBox": {
            "center": {"x": 0, "y": 0, "z": 0}, "size": {"x": 1, "y": 1, "z": 1}}}], "x.json")
    with pytest.raises(UserError, match="off-grid points"):
        check_grid([[0.0, 0.25], [0.1, 0.5]], "r.npy")
    np.testing.assert_allclose(check_grid([[0.5, 0.25], [0.5, 0.25]], "r.npy"), [[0.5, 0.25]])


def test_bank_cache_reused_rebuilt_when_damaged_and_invalidated_by_its_inputs(tmp_path, monkeypatch):
    """load_bank's cache, with the compile itself replaced by a counter around a one-scene bank."""
    import zson_jax.scenes as SC
    from conftest import make_scene, obj

    tiny = SC.build_bank({"FloorPlan1": make_scene([obj("T", "Toaster", [1.2, 1.3, -0.1], [1.3, 1.5, 0.1])],
                                                   [[0, 0], [0.25, 0]])}, scenes=("FloorPlan1",))
    builds = []
    monkeypatch.setenv("ZSON_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(SC, "read_package", lambda package: {"read": package.read_bytes()})
    monkeypatch.setattr(SC, "build_bank", lambda raw, detect_distance: builds.append(raw["read"]) or tiny)
    package = tmp_path / "objects.json.gz"
    package.write_bytes(b"first")
    bank, info = SC.load_bank(package)
    assert len(builds) == 1 and info == dict(tiny[1], package=str(package))
    [cached] = (tmp_path / "cache").glob("bank-*.npz")
    again, info2 = SC.load_bank(package)  # from the cache: no compile, the same arrays
    assert len(builds) == 1 and info2 == info
    for f in SC._FIELDS:
        np.testing.assert_array_equal(getattr(again, f), getattr(bank, f))
    cached.write_bytes(cached.read_bytes()[:100])  # a damaged (truncated) cache is rebuilt and rewritten
    SC.load_bank(package)
    assert len(builds) == 2 and np.load(cached)["next_pose"].shape == tiny[0].next_pose.shape
    SC.load_bank(package)
    assert len(builds) == 2
    package.write_bytes(b"second")  # another scene file: another key, compiled again
    SC.load_bank(package)
    assert builds[-1] == b"second" and len(builds) == 3
    monkeypatch.setattr(SC, "_source_hash", lambda: "edited compiler")  # an edit of the compiler's sources
    SC.load_bank(package)
    assert len(builds) == 4 and len(list((tmp_path / "cache").glob("bank-*.npz"))) == 3
    SC.load_bank(package, detect_distance=5.0)  # another detection range: a file of its own, the default's kept
    SC.load_bank(package, detect_distance=5.0)
    assert len(builds) == 5 and len(list((tmp_path / "cache").glob("bank-*-detect5.0.npz"))) == 1
    SC.load_bank(package)
    assert len(builds) == 5


def test_scene_compile_spawns_workers_only_under_a_safe_main(monkeypatch):
    """A spawned worker runs the top level of the parent's main script: a user's script without a __main__
    guard would run again in every worker, so its compile stays in-process."""
    import importlib.machinery
    import types

    import zson_jax.scenes as SC

    script = types.ModuleType("__main__")
    script.__file__, script.__spec__ = "/home/user/my_experiment.py", None
    monkeypatch.setitem(sys.modules, "__main__", script)
    assert not SC._spawn_safe()
    script.__spec__ = importlib.machinery.ModuleSpec("zson_jax.train", None)  # python -m zson_jax.train
    assert SC._spawn_safe()
    script.__spec__ = importlib.machinery.ModuleSpec("my_experiment", None)  # python -m my_experiment
    assert not SC._spawn_safe()
    monkeypatch.setitem(sys.modules, "__main__", types.ModuleType("__main__"))  # python -c, a notebook
    assert SC._spawn_safe()
