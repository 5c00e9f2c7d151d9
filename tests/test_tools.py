"""The user tools on a real tiny run: learning-curve plots, episode pictures."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from test_cli import TINY, assert_user_error, call, reference_file
from test_sweep import ARGS as SWEEP_ARGS
from test_sweep import NAMES as SWEEP_NAMES


@pytest.mark.heavy(35)
def test_plots_and_pictures_of_a_tiny_run(tmp_path):
    """One test, so that the runs are trained once on one worker: test_sweep's 2 x 2 sweep (its compiled
    programs, shared through the suite's compilation cache) with evaluations during training, which leave its
    training as recorded; its member seed=0,lr=7e-4 is the single run whose plots and episode pictures are
    checked (a member is a run directory like any other), the sweep's seeds the bands."""
    sweep = tmp_path / "sweep"
    r = call("zson_jax.sweep", *SWEEP_ARGS, "eval_every=50", f"out_dir={sweep}")
    assert r.returncode == 0, r.stderr[-2000:]
    for n in SWEEP_NAMES:
        rows = [json.loads(ln) for ln in (sweep / n / "metrics.jsonl").read_text().splitlines()]
        ref = [json.loads(ln) for ln in reference_file(f"sweep_reference/sweep/{n}/metrics.jsonl").read_text()
               .splitlines()]
        assert [{k: v for k, v in row.items() if k != "eval"} for row in rows] == ref, n
        assert sum("eval" in row for row in rows) == 2, n
    run = sweep / SWEEP_NAMES[0]
    for check in (plot_runs_and_sweeps, plot_bad_input, visualize_writes_one_frame_per_step, visualize_bad_input,
                  greedy_evaluation):
        out = tmp_path / check.__name__
        out.mkdir()
        check((run, sweep), out)


def png_size(path):
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def plot_runs_and_sweeps(tiny_run, tmp_path):
    run, sweep = tiny_run
    r = call("zson_jax.plot", f"run_dir={run}")
    assert r.returncode == 0, r.stderr
    w, h = png_size(run / "curves.png")
    assert w > 1000 and h > 700  # the evaluation panels make it two rows of four
    out = tmp_path / "both.png"
    for seeds in ("band", "lines"):
        r = call("zson_jax.plot", f"run_dir={run}", f"run_dir={sweep}", f"out={out}", f"seeds={seeds}", "x=env_steps")
        assert r.returncode == 0 and out.exists(), r.stderr
        png_size(out)
    from zson_jax.plot import curves, eval_series, read_metrics

    entries = curves([sweep])  # the two seeds of each learning rate form one entry
    assert [e["label"] for e in entries] == ["lr=7e-4", "lr=1e-3"]
    assert all(sorted(s for s, _ in e["seeds"]) == ["0", "1"] for e in entries)
    evals = eval_series(read_metrics(run), "episodes")
    assert {k[:2] for k in evals} == {("eval", "unseen"), ("eval", "seen")}
    assert len(evals[("eval", "seen", "SR")][0]) == 2  # at 50 and 100 episodes


def plot_bad_input(tiny_run, tmp_path):
    run, _ = tiny_run
    assert_user_error(call("zson_jax.plot"), "pass run_dir=DIR")
    assert_user_error(call("zson_jax.plot", f"run_dir={tmp_path / 'none'}"), "no such directory")
    assert_user_error(call("zson_jax.plot", f"run_dir={tmp_path}"), "no metrics.jsonl")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text() + "{trunc\n")
    assert_user_error(call("zson_jax.plot", f"run_dir={bad}"), f"{bad / 'metrics.jsonl'}, line")
    assert_user_error(call("zson_jax.plot", f"run_dir={run}", "smoth=3"), "unknown key 'smoth' (did you mean: smooth")
    assert_user_error(call("zson_jax.plot", f"run_dir={run}", "out=a.jpg"), "PNG")


def test_trailing_mean():
    from zson_jax.plot import trailing_mean

    np.testing.assert_allclose(trailing_mean([1, 2, 3, 4, 5], 2), [1, 1.5, 2.5, 3.5, 4.5])
    np.testing.assert_allclose(trailing_mean([1, 2, 3], 1), [1, 2, 3])
    np.testing.assert_allclose(trailing_mean([2, 4, 6, 8], 3), [2, 3, 4, 6])
    assert json.dumps(list(trailing_mean([1.0], 5))) == "[1.0]"


def visualize_writes_one_frame_per_step(tiny_run, tmp_path):
    run, _ = tiny_run
    from zson_jax import evaluation as EV
    from zson_jax.run import load_run

    cfg, ex, _, _, runner = load_run(run)
    episodes = ex.episodes()
    s1, n1 = EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, ex.env_params, episodes,
                         seed=cfg.eval_seed)
    s2, n2, tr = EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, ex.env_params,
                             episodes, seed=cfg.eval_seed, trace=True)
    # the traced evaluator runs the same episodes with the same actions as the one eval.json counts
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(n1, n2)
    seen = np.flatnonzero(episodes["group"] == 1)
    k = 3
    i = seen[k]
    nxt = np.asarray(ex.bank.next_pose)
    for t in range(n2[i] - 1):  # the trace is a walk of the pose graph
        assert tr["pose"][t + 1, i] == nxt[tr["pose"][t, i], tr["action"][t, i]]
    r = call("zson_jax.visualize", f"run_dir={run}", f"episode={k}", "group=seen")
    assert r.returncode == 0, r.stderr
    gif, png = run / f"episode_seen_{k}.gif", run / f"episode_seen_{k}.png"
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == n2[i]
    png_size(png)
    assert f"seen episode {k} of {len(seen)}" in r.stdout
    for choice in ("worst", "random"):
        r = call("zson_jax.visualize", f"run_dir={run}", f"episode={choice}", f"out={tmp_path / choice}")
        assert r.returncode == 0, r.stderr
        assert (tmp_path / f"{choice}.gif").exists() and (tmp_path / f"{choice}.png").exists()


def visualize_bad_input(tiny_run, tmp_path):
    run, _ = tiny_run
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "episode=100000"), "the group has episodes 0..")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "episode=first"), "an index, best, worst or random")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "group=both"), "must be unseen or seen")
    assert_user_error(call("zson_jax.visualize", f"run_dir={tmp_path}"), "is not a run directory")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "checkpoint=7"), "checkpoint=7 not found")


def test_any_target_visibility_L_and_masked_row(bank):
    """target=CLASS's tables: the visibility from the compiled detections equals the geometry's; L is 1 exactly
    where the class is seen and a shortest path elsewhere; the class's input row is masked unless kept."""
    from zson_jax import any_target as AT
    from zson_jax import env as E
    from zson_jax.config import TrainConfig
    from zson_jax.ithor import read_package
    from zson_jax.run import Experiment
    from zson_jax.vocab import VOCAB_INDEX

    b, info = bank
    raw = read_package()
    ex = Experiment(TrainConfig(split="18_4"), bank_info=bank)
    vis = AT.visibility("Microwave", b, info, raw)
    np.testing.assert_array_equal(vis, AT.visibility("Microwave", b, info, raw, geometry=True))
    assert vis.any()
    p, found = AT.target_params(ex, "Microwave", False, raw)
    kitchens = [s for s in np.array(info["scenes"])[found]]
    assert kitchens and all(int(s[9:]) in range(21, 31) for s in kitchens)  # test kitchens only
    L = np.asarray(p.bank.L)[:, AT.SLOT]
    np.testing.assert_array_equal(L == 1, vis)
    nxt = np.asarray(b.next_pose)
    reach = L < 32000
    assert (L[reach & ~vis] == 1 + L[nxt[reach & ~vis]].min(1)).all()  # Bellman's equation of the path
    kept, _ = AT.target_params(ex, "Microwave", True, raw)
    r = list(ex.split.rows).index(VOCAB_INDEX["Microwave"])
    pose = jnp.int32(np.flatnonzero(vis)[0])
    new = jnp.int32(AT.NEW)
    masked_obs = np.asarray(E.observe(p, pose, new, kernel=True))
    kept_obs = np.asarray(E.observe(kept, pose, new, kernel=True))
    np.testing.assert_array_equal(masked_obs, np.asarray(E.observe(p, pose, new)))  # kernel == XLA path
    assert kept_obs[r, 0] == 1.0 and (masked_obs[r, :4] == 0).all()
    assert masked_obs[r, 4] == kept_obs[r, 4] == pytest.approx(1.0, abs=1e-6)  # its own CS is 1
    others = np.arange(len(masked_obs)) != r
    np.testing.assert_array_equal(masked_obs[others], kept_obs[others])


def test_evaluate_target_and_own_word_vectors(tmp_path):
    """A run trained with a made-up word file, then evaluated zero-shot on Faucet: a type outside the detection
    vocabulary whose word the file has (its visibility from the geometry)."""
    from zson_jax.embeddings import split_camel
    from zson_jax.vocab import TARGETS, VOCAB

    rng = np.random.default_rng(0)
    words = sorted({w for n in (*VOCAB, *TARGETS, "Faucet") for w in split_camel(n)})
    glove = tmp_path / "mine.8d.txt"
    glove.write_text("".join(f"{w} {' '.join(f'{x:.5f}' for x in rng.normal(size=8))}\n" for w in words))
    run = tmp_path / "run"
    r = call("zson_jax.train", *TINY, "total_episodes=30", f"glove={glove}", f"out_dir={run}")
    assert r.returncode == 0, r.stderr[-2000:]
    r = call("zson_jax.evaluate", f"run_dir={run}", "target=Faucet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((run / "eval_target=Faucet.json").read_text())
    assert res["target"] == "Faucet" and set(res) >= {"Faucet", "found_in", "checkpoint"}
    assert res["training_target"] == "" and "not zero-shot" not in r.stderr  # outside the vocabulary: never trained
    rooms = res["Faucet"]["by_room"]
    assert set(rooms) <= {"Kitchen", "Bathroom"} and res["Faucet"]["L>=1"]["episodes"] == 2 * len(rooms)
    assert all(int(s[9:]) % 100 > 20 for s in res["found_in"])
    eps = json.loads((run / "episodes_target=Faucet.json").read_text())
    assert set(eps["slot"]) == {6} and min(eps["L"]) >= 1
    assert_user_error(call("zson_jax.evaluate", f"run_dir={run}", "target=Faucett"), "did you mean: Faucet")
    assert_user_error(call("zson_jax.evaluate", f"run_dir={run}", "target=Toaster", "keep_target_row=true"),
                      "Toaster is an unseen class of the split")
    assert_user_error(call("zson_jax.evaluate", f"run_dir={run}", "keep_target_row=true"), "applies with target=")
    glove.write_text("".join(ln + "\n" for ln in glove.read_text().splitlines() if not ln.startswith("faucet ")))
    # (the run's word file changed: its vector for Faucet is gone)
    assert_user_error(call("zson_jax.evaluate", f"run_dir={run}", "target=Faucet"), "lacks class 'Faucet'")


def test_evaluate_target_says_whether_the_class_was_a_possible_training_target():
    """`evaluate target=X` is zero-shot only where X was never a target in training: not a seen class of the split,
    and, in a run with vocabulary-target episodes, not a class those drew in its training scenes."""
    from zson_jax.config import TrainConfig, parse_overrides
    from zson_jax.evaluate import training_target
    from zson_jax.run import Experiment
    from zson_jax.vocab import VOCAB, parse_split

    plain = Experiment(parse_overrides(TrainConfig, ["split=18_4", "vocab_targets=0", "hide_target=0"]))
    assert training_target(plain, "Mug") == "one of the split's seen classes"
    assert training_target(plain, "Toaster") == ""  # unseen in 18_4
    recipe = Experiment(parse_overrides(TrainConfig, ["split=18_4"]))
    ep, rows = recipe.env_params, list(parse_split("18_4").rows)
    drawn = VOCAB[rows[int(np.asarray(ep.vocab_rows)[int(np.asarray(ep.room_scenes)[0, 0]), 0])]]
    assert training_target(recipe, drawn).startswith("a vocabulary target") and training_target(plain, drawn) == ""


def test_export_offline_reads_back_as_the_bank(bank, tmp_path):
    """The exported files, read back as the released code reads them (networkx's node-link graph, the
    objects_bb boxes through the release's list_from_raw_obj formula), equal the bank's pose graph, visibility
    and detection features."""
    import networkx as nx

    from zson_jax.vocab import VOCAB, vocab_class

    from zson_jax.ithor import read_package

    b, info = bank
    raw = read_package()
    scenes = ["FloorPlan1", "FloorPlan402"]
    r = call("zson_jax.scenes.__main__", "export-offline", f"out={tmp_path}", f"scenes={','.join(scenes)}")
    assert r.returncode == 0, r.stderr
    for name in scenes:
        s = info["scenes"].index(name)
        d = tmp_path / name
        off, n = int(b.pose_offset[s]), int(b.num_poses[s])
        grid = json.loads((d / "grid.json").read_text())
        pos_off = off // 16
        xz = np.asarray(b.positions)[pos_off:pos_off + n // 16]
        np.testing.assert_allclose([[g["x"], g["z"]] for g in grid], xz, atol=1e-6)
        names = [f"{x:0.2f}|{z:0.2f}|{45 * r}|{30 * h}" for x, z in xz for r in range(8) for h in range(2)]
        index = {k: i for i, k in enumerate(names)}
        graph = nx.node_link_graph(json.loads((d / "graph.json").read_text()), edges="links")
        assert graph.is_directed() and graph.number_of_nodes() == n
        got = {(index[u], index[v]) for u, v in graph.edges()}
        nxt = np.asarray(b.next_pose)[off:off + n] - off
        want = {(p, int(q)) for p in range(n) for q in nxt[p, :5] if q != p}
        assert got == want
        vmap = json.loads((d / "visible_object_map.json").read_text())
        types = {o.object_id: o.object_type for o in raw[name].objects}
        det = np.asarray(b.det_class)[off:off + n]
        for c in np.unique(det[det >= 0]):
            states = {index[st] for oid, sts in vmap.items() if vocab_class(types[oid]) == c for st in sts}
            assert states == set(np.flatnonzero((det == c).any(1))), VOCAB[c]
        bb = json.loads((d / "objects_bb.json").read_text())
        feat = np.asarray(b.det_feat)[off:off + n]
        for p in range(0, n, 7):
            for k in np.flatnonzero(det[p] >= 0):
                v = [x for t, boxes in bb[names[p]].items() if vocab_class(t) == det[p, k] for x in boxes]
                x1, y1, x2, y2 = v[0::4], v[1::4], v[2::4], v[3::4]
                ref = [np.sum(x1 + x2) / len(x1 + x2) / 300, np.sum(y1 + y2) / len(y1 + y2) / 300,
                       abs(max(x2) - min(x1)) * abs(max(y2) - min(y1)) / 300 / 300]
                np.testing.assert_allclose(ref, feat[p, k], atol=2e-3)


def dump_metadata(raw_scene):
    """A RawScene back as AI2-THOR's event.metadata["objects"] list (a Floor object bounds the room)."""
    vec = lambda v: {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}  # noqa: E731
    objs = [{"objectId": o.object_id, "objectType": o.object_type, "position": vec(o.position),
             "axisAlignedBoundingBox": {"center": vec(o.center), "size": vec(o.size)}, "openable": o.openable,
             "isOpen": o.is_open, "parentReceptacles": list(o.parents)} for o in raw_scene.objects]
    lo, hi = raw_scene.floor_lo, raw_scene.floor_hi
    objs.append({"objectId": "Floor|+00.00|+00.00|+00.00", "objectType": "Floor",
                 "axisAlignedBoundingBox": {"center": vec((lo + hi) / 2), "size": vec(hi - lo)}})
    return objs


def test_scenes_import_trains_and_evaluates_on_own_houses(bank, tmp_path):
    """Four iTHOR floorplans dumped as a user would (object metadata, GetReachablePositions lists) under other
    names: the imported bank compiles them to the same pose graphs and detections, and trains and evaluates."""
    from zson_jax.ithor import read_package
    from zson_jax.scenes import load_bank

    b, info = bank
    raw = read_package()
    objects, reach = tmp_path / "objects", tmp_path / "reachable"
    objects.mkdir()
    reach.mkdir()
    source = {"HouseA": ("FloorPlan1", "Kitchen", "train"), "HouseB": ("FloorPlan21", "Kitchen", "test"),
              "HouseC": ("FloorPlan401", "Bathroom", "train"), "HouseD": ("FloorPlan421", "Bathroom", "test")}
    for name, (fp, room, split) in source.items():
        sc = raw[fp]
        (objects / f"{name}.json").write_text(json.dumps(dump_metadata(sc)))
        pts = sc.reachable_alfred if sc.reachable_allenact is None else np.concatenate(
            [sc.reachable_alfred, sc.reachable_allenact])
        (reach / f"{name}.json").write_text(json.dumps([{"x": float(x), "y": 0.9, "z": float(z)} for x, z in pts]))
    rooms = tmp_path / "rooms.json"
    rooms.write_text(json.dumps({n: {"room": r, "split": s} for n, (_, r, s) in source.items()}))
    out = tmp_path / "houses.json.gz"
    args = [f"objects={objects}", f"reachable={reach}", f"out={out}", f"rooms={rooms}"]
    r = call("zson_jax.scenes.__main__", "import", *args)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["scenes"] == 4
    mine, minfo = load_bank(out)
    assert minfo["scenes"] == ["HouseA", "HouseB", "HouseC", "HouseD"]
    np.testing.assert_array_equal(np.asarray(mine.is_train), [True, False, True, False])
    for i, (name, (fp, _, _)) in enumerate(source.items()):
        s = info["scenes"].index(fp)
        o, n = int(b.pose_offset[s]), int(b.num_poses[s])
        mo = int(mine.pose_offset[i])
        assert int(mine.num_poses[i]) == n
        np.testing.assert_array_equal(np.asarray(mine.next_pose)[mo:mo + n] - mo, np.asarray(b.next_pose)[o:o + n] - o)
        km = mine.det_class.shape[1]  # the imported bank's own width (the most detections of one of its poses)
        np.testing.assert_array_equal(np.asarray(mine.det_class)[mo:mo + n], np.asarray(b.det_class)[o:o + n, :km])
        assert (np.asarray(b.det_class)[o:o + n, km:] == -1).all()
        np.testing.assert_array_equal(np.asarray(mine.success)[mo:mo + n], np.asarray(b.success)[o:o + n])
    run = tmp_path / "run"
    r = call("zson_jax.train", *TINY, "total_episodes=30", f"bank={out}", f"out_dir={run}")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((run / "eval.json").read_text())
    assert set(res["seen"]["by_room"]) <= {"Kitchen", "Bathroom"} and res["seen"]["L>=1"]["episodes"] == 4
    eps = json.loads((run / "episodes.json").read_text())
    assert set(eps["scene"]) <= {1, 3}  # the test houses
    # malformed input: one line naming the file and the field
    (objects / "HouseE.json").write_text(json.dumps(dump_metadata(raw["FloorPlan2"])))
    assert_user_error(call("zson_jax.scenes.__main__", "import", *args), "scene HouseE: its room type and split")
    rooms.write_text(json.dumps({**{n: {"room": r, "split": s} for n, (_, r, s) in source.items()},
                                 "HouseE": {"room": "Kitchen", "split": "train"}}))
    assert_user_error(call("zson_jax.scenes.__main__", "import", *args), "no reachable positions for HouseE")
    (reach / "HouseE.json").write_text('[{"x": 0.1, "z": 0.2}]')
    assert_user_error(call("zson_jax.scenes.__main__", "import", *args), "off-grid points")
    (reach / "HouseE.json").write_text('[{"x": 0.25}]')
    assert_user_error(call("zson_jax.scenes.__main__", "import", *args),
                      f"malformed reachable file {reach / 'HouseE.json'}")
    (objects / "HouseE.json").write_text(json.dumps([{"objectId": "x", "objectType": "Mug"}]))
    assert_user_error(call("zson_jax.scenes.__main__", "import", *args),
                      f"malformed scene metadata {objects / 'HouseE.json'}: object 0 lacks objectId, objectType or "
                      "axisAlignedBoundingBox")


def test_progress_lines_in_a_log(monkeypatch, capsys):
    """Without a terminal (nohup, a batch job) the progress bar is a line per interval: episodes done, the
    postfix, elapsed time and what is left at the last interval's rate, the resumed episodes not counted in it."""
    from zson_jax import loop

    clock = iter([0.0, 0.0, 10.0, 70.0, 130.0, 135.0])
    monkeypatch.setattr(loop.time, "perf_counter", lambda: next(clock))
    bar = loop.LogProgress(total=10_000, initial=0)
    bar.update(4_000)  # what the resumed members had done (t=0): the rate's baseline
    bar.set_postfix(sps="4,200")
    bar.update(100)  # t=10: inside the interval, no line
    bar.update(500)  # t=70: 600 episodes in 70 s since the baseline
    bar.update(600)  # t=130: 600 in 60 s -> 5,200 left at 10 episodes/s
    bar.close()  # t=135: nothing new since the last line
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["progress: 4,600 / 10,000 episodes (46.0%), sps 4,200, 0:01:10 elapsed, about 0:10:30 left",
                     "progress: 5,200 / 10,000 episodes (52.0%), sps 4,200, 0:02:10 elapsed, about 0:08:00 left"]


def greedy_evaluation(tiny_run, tmp_path):
    """actions=greedy takes the policy's most probable action: the key plays no part (two seeds, the same
    episodes: the same outcomes, where sampled actions differ), and the command writes a file of its own."""
    run, _ = tiny_run
    from zson_jax import evaluation as EV
    from zson_jax.run import load_run

    cfg, ex, _, _, runner = load_run(run)
    episodes = ex.episodes()
    out = {(a, s): EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, ex.env_params,
                               episodes, seed=s, actions=a) for a in EV.ACTION_CHOICES for s in (0, 1)}
    np.testing.assert_array_equal(out["greedy", 0][1], out["greedy", 1][1])
    np.testing.assert_array_equal(out["greedy", 0][0], out["greedy", 1][0])
    assert not np.array_equal(out["sampled", 0][1], out["sampled", 1][1])
    own = (run / "eval.json").read_bytes()
    r = call("zson_jax.evaluate", f"run_dir={run}", "actions=greedy")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "greedy)" in r.stdout
    res = json.loads((run / "eval_actions=greedy.json").read_text())
    assert res["actions"] == "greedy" and res["unseen"]["L>=1"]["episodes"] == (episodes["group"] == 0).sum()
    success = np.asarray(out["greedy", 0][0], float)
    assert res["unseen"]["L>=1"]["SR"] == round(100 * success[episodes["group"] == 0].mean(), 2)
    assert (run / "eval.json").read_bytes() == own
