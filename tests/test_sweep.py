"""`python -m zson_jax.sweep`: members equal the runs made alone, a SIGKILLed sweep resumes to the same files,
an ablation sweep runs as one program per code path, and bad input gets one line and exit 2."""

import json
import subprocess
import sys

import pytest
from test_cli import TINY, assert_equals_reference, assert_user_error, call, kill_after_checkpoint

from zson_jax import sweep

# tests/data/sweep_reference: tests/data/make_sweep_reference.sh makes it (per CPU where it differs: test_cli)
# checkpoint_every does not change what a run computes (the references were made with 2): fewer saves, a faster test
ARGS = [*(a for a in TINY if not a.startswith(("checkpoint_every=", "lr="))), "checkpoint_every=10",
        "total_episodes=100", "seed=0,1", "lr=7e-4,1e-3"]
NAMES = ("seed=0,lr=7e-4", "seed=0,lr=1e-3", "seed=1,lr=7e-4", "seed=1,lr=1e-3")


@pytest.mark.heavy(45)
def test_sigkilled_2x2_sweep_resumes_to_the_uninterrupted_files_and_equals_runs_alone(tmp_path):
    out = tmp_path / "sw"
    p = subprocess.Popen([sys.executable, "-m", "zson_jax.sweep", *ARGS, f"out_dir={out}"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kill_after_checkpoint(p, out / NAMES[0] / "checkpoints", 10)
    assert not any((out / n / "eval.json").exists() for n in NAMES), "the sweep finished before it could be killed"
    r = call("zson_jax.sweep", *ARGS, f"out_dir={out}", "resume=true")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed from checkpoint" in r.stderr
    listing = json.loads((out / "sweep.json").read_text())
    assert [m["name"] for m in listing["members"]] == list(NAMES) and len(listing["programs"]) == 1
    for n in NAMES:
        for f in ("metrics.jsonl", "eval.json", "eval_random.json"):  # as the uninterrupted sweep wrote them
            assert_equals_reference(out / n / f, f"sweep_reference/sweep/{n}/{f}")
        # and the evaluation equals that of the same settings run alone with `python -m zson_jax.train`
        assert_equals_reference(out / n / "eval.json", f"sweep_reference/single/{n}/eval.json")
        cfg = json.loads((out / n / "config.json").read_text())
        assert cfg["out_dir"] == str(out / n) and cfg["total_episodes"] == 100
    # a second sweep into the same directory without resume is refused, nothing touched
    assert_user_error(call("zson_jax.sweep", *ARGS, f"out_dir={out}"), "already holds a sweep")


@pytest.mark.heavy(55)
def test_ablation_sweep_runs_two_programs_of_four_members(tmp_path):
    out = tmp_path / "abl"
    # TINY's static settings: the self-attention program is the 2 x 2 sweep's (four members, the same shapes),
    # compiled once between the two tests through the suite's compilation cache
    args = [*(a for a in TINY if not a.startswith("checkpoint_every=")), "self_attention=true,false",
            "partial_reward=true,false", "seed=0,1", f"out_dir={out}"]
    r = call("zson_jax.sweep", *args, "total_episodes=8")
    assert r.returncode == 0, r.stderr[-3000:]
    lines = {p: len((p / "metrics.jsonl").read_text().splitlines()) for p in out.iterdir() if p.is_dir()}
    # a finished sweep extended: every member continues from its last checkpoint to the raised length
    r = call("zson_jax.sweep", *args, "total_episodes=16", "resume=true")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stderr.count("resumed from checkpoint") == 8
    for p, n in lines.items():
        assert len((p / "metrics.jsonl").read_text().splitlines()) > n
        assert json.loads((p / "config.json").read_text())["total_episodes"] == 16
    listing = json.loads((out / "sweep.json").read_text())
    # partial_reward is traced: the four settings make two programs (self-attention on / off) of four members
    assert len(listing["members"]) == 8 and [len(p["members"]) for p in listing["programs"]] == [4, 4]
    assert "2 program(s)" in r.stdout
    # the traced flag reaches its member: the same seed with and without the partial reward trains differently
    for sa in ("true", "false"):
        on, off = (out / f"self_attention={sa},partial_reward={pr},seed=0" / "metrics.jsonl" for pr in ("true", "false"))
        assert on.read_text() != off.read_text(), sa
    for m in listing["members"]:
        d = out / m["dir"]
        cfg = json.loads((d / "config.json").read_text())
        assert {k: str(cfg[k]).lower() for k in ("self_attention", "partial_reward", "seed")} == m["settings"]
        assert json.loads((d / "eval.json").read_text())["model"] == "ssnet"
        assert (d / "metrics.jsonl").read_text().strip() and (d / "checkpoints").is_dir()
    # a member is a run directory like any other: the evaluator reads it unchanged
    member = out / listing["members"][-1]["dir"]
    before = (member / "eval.json").read_bytes()
    r = call("zson_jax.evaluate", f"run_dir={member}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (member / "eval.json").read_bytes() == before


@pytest.mark.parametrize("args,msg", [
    (["seed=0,1", "lr=1e-3,"], "lr='1e-3,': an empty value in the list"),
    (["seed=0,1,0"], "seed='0,1,0': the value '0' is repeated"),
    (["seed=0,1", "out_dir=a,b"], "out_dir takes one value, not a list"),
    (["seed=0,1", "resume=true,false"], "resume takes one value, not a list"),
    (["seed=0,1", "lrr=1e-3,3e-3"], "unknown key 'lrr' (did you mean: lr"),
    (["lr=1e-3"], "nothing to sweep"),
    (["seed=0,1", "lr=1e-3,0.001"], "are the same run"),
    (["seed=0,1", "num_envs=4,x"], "num_envs='x': expected a value of type int"),
    (["seed=0,1", "model=ssnet,random"], "model=random has no parameters to train"),
    (["seed=0,1", "seed=2"], "key 'seed' is given twice"),
    (["seed=0,1", "devices=2"], "a sweep runs on one device"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, msg):
    out = tmp_path / "bad"
    assert sweep.main([*args, f"out_dir={out}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert not out.exists()


def test_custom_splits_in_a_sweep_use_semicolons():
    assert sweep.split_values("split", "Toaster,Laptop") == ["Toaster,Laptop"]
    assert sweep.split_values("split", "Toaster,Laptop;Pillow") == ["Toaster,Laptop", "Pillow"]
    assert sweep.split_values("split", "18_4,14_8") == ["18_4", "14_8"]
    _, members = sweep.parse(["split=Toaster,Laptop;18_4", "out_dir=x"])
    assert [m.name for m in members] == ["split=Toaster,Laptop", "split=18_4"]
    groups = sweep.programs(sweep.parse(["seed=0,1", "num_envs=4,8", "lr=1e-3,2e-3"])[1])
    assert [len(g) for g in groups] == [4, 4]  # num_envs fixes shapes: two programs of four vmapped members
    groups = sweep.programs(sweep.parse(["seed=0,1", "lr_final_scale=1,0.1", "lr_decay_episodes=1000,2000"])[1])
    assert [len(g) for g in groups] == [8]  # the schedule is traced: one program
    groups = sweep.programs(sweep.parse(["seed=0,1", "holdout_val=true,false"])[1])
    assert [len(g) for g in groups] == [2, 2]  # the training scenes' table changes shape: a program each


def test_settings_all_members_share_are_one_unbatched_value():
    import chex
    import jax.numpy as jnp

    from zson_jax import learning as Lr
    from zson_jax import loop

    hps = [Lr.HParams.make(lr=lr, vocab_targets=0.5, hide_target=h) for lr, h in ((1e-3, 0.25), (7e-4, 0.25),
                                                                                   (1e-3, 0.5))]
    hp, axes = loop.member_hparams(hps)
    # the differing ones stacked in member order, the shared ones once (a branch on them stays a branch)
    assert axes.lr == 0 and axes.hide_target == 0 and axes.vocab_targets is None and axes.entropy_coef is None
    chex.assert_trees_all_equal(hp.lr, jnp.asarray([1e-3, 7e-4, 1e-3], jnp.float32))
    chex.assert_trees_all_equal(hp.hide_target, jnp.asarray([0.25, 0.25, 0.5], jnp.float32))
    chex.assert_shape((hp.vocab_targets, hp.partial_reward), ((), ()))
    assert float(hp.vocab_targets) == 0.5 and bool(hp.partial_reward)


def test_memory_refusal_before_anything_is_written(tmp_path, monkeypatch):
    from zson_jax import loop

    monkeypatch.setattr(loop, "available_memory", lambda: 8 * 2**30)  # the same on every machine
    out = tmp_path / "huge"
    # 2,000,000 environments' state alone is 11 GiB: refused before the compile
    assert_user_error(call("zson_jax.train", "num_envs=2000000", "rollout_steps=20", f"out_dir={out}"),
                      "needs about 11.3 GiB (its training state alone), more than the 8.0 GiB available")
    assert not out.exists()
    # two members of 400,000 hold 4.5 GiB of state, and their 20-step rollouts far more: refused after it
    assert_user_error(call("zson_jax.sweep", "num_envs=400000", "rollout_steps=20", "seed=0,1", f"out_dir={out}"),
                      "GiB (XLA's count of the training call), more than the 8.0 GiB available")
    assert not out.exists()
