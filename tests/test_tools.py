"""The user tools on a real tiny run: learning-curve plots, episode pictures."""

import json

import numpy as np
import pytest
from PIL import Image

from test_cli import TINY, assert_user_error, call


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 200-episode run with evaluations during training, and a two-seed sweep of 60 episodes."""
    d = tmp_path_factory.mktemp("tools")
    run = d / "run"
    r = call("zson_jax.train", *TINY, "total_episodes=200", "eval_every=100", f"out_dir={run}")
    assert r.returncode == 0, r.stderr[-2000:]
    sweep = d / "sweep"
    r = call("zson_jax.sweep", *TINY, "total_episodes=60", "seed=0,1", f"out_dir={sweep}")
    assert r.returncode == 0, r.stderr[-2000:]
    return run, sweep


def png_size(path):
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_plot_runs_and_sweeps(tiny_run, tmp_path):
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

    [entry] = curves([sweep])  # the two seeds of the sweep form one entry
    assert sorted(s for s, _ in entry["seeds"]) == ["0", "1"]
    evals = eval_series(read_metrics(run), "episodes")
    assert {k[:2] for k in evals} == {("eval", "unseen"), ("eval", "seen")}
    assert len(evals[("eval", "seen", "SR")][0]) == 2  # at 100 and 200 episodes


def test_plot_bad_input(tiny_run, tmp_path):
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


def test_visualize_writes_one_frame_per_step(tiny_run, tmp_path):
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


def test_visualize_bad_input(tiny_run, tmp_path):
    run, _ = tiny_run
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "episode=100000"), "the group has episodes 0..")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "episode=first"), "an index, best, worst or random")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "group=both"), "must be unseen or seen")
    assert_user_error(call("zson_jax.visualize", f"run_dir={tmp_path}"), "is not a run directory")
    assert_user_error(call("zson_jax.visualize", f"run_dir={run}", "checkpoint=7"), "checkpoint=7 not found")
