"""Command lines: bad input gets one clear line and exit 2; runs reproduce; a SIGKILLed run resumes exactly."""

import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from zson_jax.config import from_saved
from zson_jax.timing import CPU_FEATURES, cpu_info

# lr=7e-4 at a constant rate, no entropy floor, bfloat16 products, no hidden or vocabulary episodes: the defaults
# when the stored references were made
TINY = ["split=18_4", "num_envs=4", "rollout_steps=5", "updates_per_call=2", "checkpoint_every=10",
        "eval_episodes_per_room=2", "lr=7e-4", "lr_final_scale=1", "entropy_floor=0", "matmul_dtype=bfloat16",
        "hide_target=0", "vocab_targets=0"]
# the paths the stored references were made with (what a run whose config.json lacks the keys takes)
XLA_TINY = [*TINY, "attention=xla", "weight_grad=per_step"]


def run(module, *args, env=None, timeout=300):
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=e,
                          timeout=timeout)


def call(module, *args):
    """A command's main(argv) in this process (no interpreter start, bank and compiled programs shared):
    what `run` returns, for the checks that need no process of their own."""
    import contextlib
    import importlib
    import io

    out, err = io.StringIO(), io.StringIO()
    handler = signal.getsignal(signal.SIGINT)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = importlib.import_module(module).main(list(args))
    finally:
        signal.signal(signal.SIGINT, handler)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def assert_user_error(r, msg):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert msg in lines[0], lines[0]


def test_a_resume_keeps_what_its_preset_set_when_the_run_started(tmp_path):
    """preset=paper became the paper's own episodes (no hidden or vocabulary targets); a run started under the old
    definition (config.json: preset paper with the recipe's shares) resumes with its own values, while a new run and
    a key given on the command line take today's."""
    import dataclasses

    from zson_jax.config import TrainConfig, parse_overrides

    out = tmp_path / "old_paper"
    out.mkdir()
    old = dataclasses.asdict(TrainConfig(preset="paper", total_episodes=900_000, eval_every=100_000))
    (out / "config.json").write_text(json.dumps({**old, "out_dir": str(out)}))
    shares = lambda c: (c.hide_target, c.hidden_partial_reward, c.vocab_targets)  # noqa: E731
    assert shares(parse_overrides(TrainConfig, ["preset=paper", f"out_dir={out}", "resume=true"])) == (0.25, False, 0.5)
    assert shares(parse_overrides(TrainConfig, ["preset=paper", f"out_dir={tmp_path / 'new'}"])) == (0.0, True, 0.0)
    given = parse_overrides(TrainConfig, ["preset=paper", f"out_dir={out}", "resume=true", "vocab_targets=0"])
    assert shares(given) == (0.25, False, 0.0)


@pytest.mark.parametrize("args,msg", [
    (["num_env=4"], "unknown key 'num_env' (did you mean: num_envs"),
    (["num_envs=abc"], "num_envs='abc': expected a value of type int"),
    (["self_attention=maybe"], "expected a value of type bool"),
    (["split=14_9"], "unknown split or class '14_9'"),
    (["split=Toastr"], "did you mean: Toaster"),
    (["split=Mirror,ToiletPaper,SoapBar,Towel,SprayBottle"], "leaves room type Bathroom without seen targets"),
    (["num_envs=0"], "num_envs=0: must be positive"),
    (["total_episodes=-5"], "total_episodes=-5: must be positive"),
    (["lr=0"], "lr=0.0: must be positive"),
    (["lr_final_scale=2"], "lr_final_scale=2.0: a share of lr, from 0 to 1"),
    (["lr_decay_episodes=0"], "lr_decay_episodes=0: must be positive"),
    (["entropy_floor=-0.5"], "entropy_floor=-0.5: must not be negative"),
    (["stop_loss_coef=nan"], "stop_loss_coef=nan: must not be negative, nor NaN"),
    (["stop_out_of_view_weight=10"], "stop_out_of_view_weight=10.0 weighs a part of the stop loss; stop_loss_coef=0 "
     "turns that loss off"),
    (["stop_loss_decay_episodes=300000"], "stop_loss_decay_episodes=300000 schedules the stop loss's weight; "
     "stop_loss_coef=0 turns that loss off"),
    (["stop_loss_coef=0.1", "stop_loss_decay_episodes=-5"], "stop_loss_decay_episodes=-5: must not be negative"),
    (["adam_eps=0"], "adam_eps=0.0: must be positive and finite"),
    (["adam_eps=nan"], "adam_eps=nan: must be positive and finite"),
    (["eval_scenes=vall"], "eval_scenes='vall': must be one of test, val (or both, as val+test) (did you mean: val"),
    (["eval_scenes=val+val"], "eval_scenes='val+val': must be one of test, val (or both, as val+test)"),
    (["model=ssnt"], "unknown model 'ssnt': models are ssnet, zs_baseline, mjolnir, random"),
    (["attention=kernl"], "attention='kernl': must be one of auto, kernel, xla (did you mean: kernel"),
    (["attention_kernel_from=0"], "attention_kernel_from=0: must be positive"),
    (["attention=kernel", "model=mjolnir"], "attention=kernel is SSNet's self-attention; model=mjolnir"),
    (["model=random"], "model=random has no parameters to train; evaluate it with"),
    (["model=mjolnir", "self_attention=false"], "self_attention=false is SSNet's ablation"),
    (["matmul_dtype=float16"], "matmul_dtype='float16': must be one of auto, float32, bfloat16"),
    (["observe=fast"], "observe='fast': must be one of auto, kernel, xla"),
    (["weight_grad=once"], "weight_grad='once': must be one of hoisted, per_step"),
    (["split=Toaster,Laptop,Toaster"], "split 'Toaster,Laptop,Toaster' names Toaster twice: list each unseen class once"),
    (["lstm_product=kernl"], "lstm_product='kernl': must be one of auto, kernel, xla (did you mean: kernel"),
    (["lstm_product=kernel", "matmul_dtype=float32"], "lstm_product=kernel is the bfloat16 product; matmul_dtype=float32"),
    (["hide_target=1.5"], "hide_target=1.5: a share of the training episodes, from 0 to 1"),
    (["hide_target=0.5", "model=mjolnir"], "hide_target is SSNet's (its rows input and partial reward); model=mjolnir"),
    (["hide_target=0", "hidden_partial_reward=false"],
     "hidden_partial_reward=false acts only in the episodes that hide_target hides; hide_target=0"),
    (["shuffle_rows=2"], "shuffle_rows=2.0: a share of the training episodes, from 0 to 1"),
    (["vocab_targets=-0.5"], "vocab_targets=-0.5: a share of the training episodes, from 0 to 1"),
    (["vocab_targets=0.5", "detect_distance=100"], "vocab_targets judges a vocabulary target's success by its "
     "detection, which is the success test only at detect_distance=1.5; detect_distance=100.0 (vocab_targets=0 "
     "turns them off)"),
    (["detect_distance=100"], "detect_distance=100.0 (vocab_targets=0 turns them off)"),  # the default's share
    (["failed_done_reward=0.5"], "failed_done_reward=0.5: a penalty, at most 0"),
    (["failed_done_reward=nan"], "failed_done_reward=nan: a penalty, at most 0"),
    (["shuffle_rows=1", "model=zs_baseline"], "shuffle_rows is SSNet's (its rows input); model=zs_baseline"),
    (["rollout_steps=31"], "rollout_steps=31: must not exceed the training episode limit train_max_steps=30"),
    (["rollout_steps=10", "train_max_steps=8"], "rollout_steps=10: must not exceed the training episode limit "
     "train_max_steps=8"),
    (["train_max_steps=0"], "train_max_steps=0: must be positive"),
    (["hidden_max_steps=-1"], "hidden_max_steps=-1: must not be negative (0: train_max_steps)"),
    (["hidden_max_steps=3"], "rollout_steps=5: must not exceed the hidden episodes' limit hidden_max_steps=3"),
    (["hide_target=0", "hidden_max_steps=100"],
     "hidden_max_steps=100 acts only in the episodes that hide_target hides; hide_target=0"),
    (["detect_distance=0"], "detect_distance=0.0: metres, must be positive and finite"),
    (["detect_distance=inf"], "detect_distance=inf: metres, must be positive and finite"),
    (["out_dir=/proc/zson"], "is not writable"),
])
def test_train_bad_input(args, msg):
    assert_user_error(call("zson_jax.train", *args), msg)


def test_ssnet_recipe_keys_are_neutral_where_they_cannot_act():
    """The default recipe's SSNet-only shares (hide_target, vocab_targets) are 0 for another model and
    hidden_partial_reward true where nothing is hidden, unless given, so that config.json says what ran; a value
    given stays and a contradiction is still refused (test_train_bad_input)."""
    from zson_jax.config import TrainConfig, parse_overrides
    from zson_jax.errors import UserError

    recipe = lambda c: (c.hide_target, c.hidden_partial_reward, c.vocab_targets, c.shuffle_rows)  # noqa: E731
    assert recipe(parse_overrides(TrainConfig, [])) == (0.25, False, 0.5, 0.0)
    assert parse_overrides(TrainConfig, ["hidden_max_steps=100"]).hidden_max_steps == 100
    with pytest.raises(UserError, match="hidden_max_steps=100 acts only in the episodes that hide_target hides"):
        parse_overrides(TrainConfig, ["hidden_max_steps=100", "model=mjolnir"])  # given, so kept and refused
    assert recipe(parse_overrides(TrainConfig, ["preset=recipe"])) == recipe(TrainConfig())
    assert recipe(parse_overrides(TrainConfig, ["preset=paper"])) == (0.0, True, 0.0, 0.0)  # the paper's episodes
    assert recipe(parse_overrides(TrainConfig, ["preset=quick"])) == (0.0, True, 0.0, 0.0)  # r11's recipe
    for model in ("zs_baseline", "mjolnir"):
        assert recipe(parse_overrides(TrainConfig, [f"model={model}"])) == (0.0, True, 0.0, 0.0)
    assert recipe(parse_overrides(TrainConfig, ["hide_target=0"])) == (0.0, True, 0.5, 0.0)
    assert recipe(parse_overrides(TrainConfig, ["hide_target=0.5", "hidden_partial_reward=true"])) == \
        (0.5, True, 0.5, 0.0)


def test_a_key_given_twice_takes_its_last_value():
    # as argparse does (scripts and these tests append overrides to a shared list); a sweep refuses it (test_sweep)
    from zson_jax.config import TrainConfig, parse_overrides

    cfg = parse_overrides(TrainConfig, ["preset=quick", "seed=1", "lr=2e-3", "seed=2"])
    assert (cfg.seed, cfg.lr) == (2, 2e-3)
    assert_user_error(call("zson_jax.train", "seed=1", "seed=x"), "seed='x': expected a value of type int")


@pytest.mark.parametrize("flags,want", [("fpu avx2 fma amx_bf16 avx512f", "bfloat16"),
                                        ("avx512_bf16 avx512f avx2", "bfloat16"), ("avx512f avx2 fma", "float32"),
                                        ("avx2 fma", "float32"), ("", "float32")])
def test_matmul_dtype_auto_follows_the_cpu_and_a_resumed_run_keeps_its_own(tmp_path, monkeypatch, flags, want):
    from zson_jax import timing
    from zson_jax.config import TrainConfig, parse_overrides

    monkeypatch.setattr(timing, "cpu_flags", lambda: flags)
    assert jax.default_backend() == "cpu"
    assert parse_overrides(TrainConfig, []).matmul_dtype == want
    assert parse_overrides(TrainConfig, ["matmul_dtype=bfloat16"]).matmul_dtype == "bfloat16"
    assert parse_overrides(TrainConfig, ["matmul_dtype=float32"]).matmul_dtype == "float32"
    other = {"bfloat16": "float32", "float32": "bfloat16"}[want]
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"matmul_dtype": other}))
    assert parse_overrides(TrainConfig, [f"out_dir={d}", "resume=true"]).matmul_dtype == other
    assert parse_overrides(TrainConfig, [f"out_dir={d}"]).matmul_dtype == want  # a new run (refused later)
    (d / "config.json").write_text(json.dumps({"seed": 0}))  # a run older than the key ran float32
    assert parse_overrides(TrainConfig, [f"out_dir={d}", "resume=true"]).matmul_dtype == "float32"
    (d / "config.json").write_text("{not json")  # check_out_dir reports it; parsing takes the machine's choice
    assert parse_overrides(TrainConfig, [f"out_dir={d}", "resume=true"]).matmul_dtype == want


def test_bad_input_from_the_real_command_line():
    assert_user_error(run("zson_jax.train", "num_env=4"), "unknown key 'num_env' (did you mean: num_envs")


def test_missing_word_vectors_and_scene_file(tmp_path, monkeypatch):
    glove = tmp_path / "g.txt"
    glove.write_text("apple 1 2 3\n")
    assert_user_error(call("zson_jax.train", *TINY, f"glove={glove}", f"out_dir={tmp_path / 'a'}"),
                      "lacks class 'AlarmClock'")
    bad = tmp_path / "scenes.json.gz"
    bad.write_bytes(b"garbage")
    monkeypatch.setenv("ZSON_SCENE_FILE", str(bad))  # read when the bank is loaded, as a fresh process would
    assert_user_error(call("zson_jax.train", *TINY, f"out_dir={tmp_path / 'b'}"), "corrupted scene file")
    assert_user_error(call("zson_jax.train", *TINY, f"out_dir={tmp_path / 'c'}", f"bank={bad}"),
                      "corrupted scene file")
    monkeypatch.setenv("ZSON_SCENE_FILE", str(tmp_path / "none.gz"))
    assert_user_error(call("zson_jax.train", *TINY, f"out_dir={tmp_path / 'd'}"), "missing scene file")
    assert not any((tmp_path / x).exists() for x in "abcd")


def test_every_key_value_command_lists_its_keys_on_help():
    for module, key in (("zson_jax.train", "num_envs=16"), ("zson_jax.sweep", "num_envs=16"),
                        ("zson_jax.evaluate", "scenes=test"), ("zson_jax.bench", "num_envs=256"),
                        ("zson_jax.visualize", "episode=best"), ("zson_jax.plot", "seeds=band")):
        for flag in ("--help", "-h", "help"):
            r = call(module, "seed=1", flag)
            assert r.returncode == 0 and not r.stderr, (module, r.stderr)
            assert r.stdout.startswith(f"`python -m {module}"), r.stdout[:300]
            assert re.search(rf"\n  {re.escape(key)}( |\n)", r.stdout), r.stdout[:300]
    r = call("zson_jax.train", "--help")
    assert "preset=" in r.stdout and "  quick: num_envs=16 rollout_steps=5" in r.stdout
    assert "  lr=0.001" in r.stdout and "Adam (amsgrad) learning rate" in r.stdout


def test_evaluate_bad_input(tmp_path):
    assert_user_error(call("zson_jax.evaluate"), "pass run_dir=DIR (a training run), or model=random split=SPLIT")
    assert_user_error(call("zson_jax.evaluate", "model=ssnet"), "model=ssnet is trained: pass run_dir=DIR")
    assert_user_error(call("zson_jax.evaluate", "model=rand"), "unknown model 'rand'")
    assert_user_error(call("zson_jax.evaluate", "model=random", "actions=argmax"),
                      "actions=argmax: expected one of sampled, greedy")
    assert_user_error(call("zson_jax.evaluate", "model=random", "actions=greedy"),
                      "actions=greedy applies to a trained policy")
    assert_user_error(call("zson_jax.evaluate", f"run_dir={tmp_path}"), "is not a run directory")
    (tmp_path / "config.json").write_text(json.dumps({"split": "18_4"}))
    assert_user_error(call("zson_jax.evaluate", f"run_dir={tmp_path}"), "no checkpoint")
    assert_user_error(call("zson_jax.evaluate", f"run_dir={tmp_path}", "episodes_per_rom=3"), "unknown key")


def read_run(d: Path):
    return (d / "metrics.jsonl").read_text(), json.loads((d / "eval.json").read_text())


REFERENCE = Path(__file__).parent / "data"
# A bfloat16 product sums in another order on a CPU without AMX or AVX512-BF16 (XLA's emulated path), so the last
# digits of bfloat16 runs depend on the CPU: tests/data/cpu=<its features>/ holds a CPU's own files where they
# differ from tests/data/'s (made on an Intel Xeon with AMX); tests/data/make_cpu_references.sh records them.
CPU_CLASS = "cpu=" + "-".join(cpu_info()["features"])


def reference_file(rel: str) -> Path:
    own = REFERENCE / CPU_CLASS / rel
    return own if own.exists() else REFERENCE / rel


def assert_equals_reference(path: Path, rel: str):
    ref = reference_file(rel)
    assert path.read_bytes() == ref.read_bytes(), (
        f"{path.name} differs from tests/data/{ref.relative_to(REFERENCE)} on this CPU ({CPU_CLASS}); a CPU "
        f"without its own references there: record them with tests/data/make_cpu_references.sh")


def kill_after_checkpoint(p: subprocess.Popen, ck: Path, step: int, timeout=240):
    """SIGKILL the process `p` as soon as its checkpoint directory `ck` holds a step >= `step`."""
    deadline = time.time() + timeout
    while time.time() < deadline and not (ck.exists() and any(c.name.isdigit() and int(c.name) >= step
                                                             for c in ck.iterdir())):
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()


def assert_matches_reference(d: Path, name: str):
    """A run's outputs equal, byte for byte, those of the same command at ee98d58 (before the model
    interface): SSNet's recorded runs stay what they were."""
    for f in ("metrics.jsonl", "eval.json", "eval_random.json"):
        assert_equals_reference(d / f, f"{name}/{f}")


def test_ssnet_ablation_matches_reference(tmp_path):
    d = tmp_path / "sa_off"
    saved = from_saved(json.loads((REFERENCE / "ssnet_reference_sa_off" / "config.json").read_text()))
    args = [f"{k}={str(saved[k]).lower() if isinstance(saved[k], bool) else saved[k]}"
            for k in ("split", "self_attention", "partial_reward", "matmul_dtype", "num_envs", "rollout_steps",
                      "updates_per_call", "checkpoint_every", "eval_episodes_per_room", "total_episodes", "lr",
                      "weight_grad", "lr_final_scale", "entropy_floor", "hide_target", "vocab_targets")]
    r = call("zson_jax.train", *args, f"out_dir={d}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert_matches_reference(d, "ssnet_reference_sa_off")


def test_random_model_evaluates_without_a_run(tmp_path):
    out = tmp_path / "rnd"
    r = call("zson_jax.evaluate", "model=random", "split=18_4", "episodes_per_room=5", f"out_dir={out}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| Random (5 episodes per room and group) |" in r.stdout and "| Random (paper) |" in r.stdout
    ev = json.loads((out / "eval_episodes_per_room=5.json").read_text())
    assert ev["model"] == "random" and ev["split"] == "18_4" and ev["unseen_classes"][0] == "Toaster"
    assert ev["unseen"]["L>=1"]["episodes"] == 4 * 5 and ev["seen"]["L>=1"]["episodes"] == 4 * 5
    assert set(ev["seen"]["by_room"]) == {"Kitchen", "LivingRoom", "Bedroom", "Bathroom"}
    eps = json.loads((out / "episodes_episodes_per_room=5.json").read_text())
    assert len(eps["scene"]) == 40 and not (out / "eval.json").exists()


@pytest.mark.heavy(23)
def test_reproducible_and_guarded_out_dir(tmp_path):
    # The reference was recorded before the attention kernel, with XLA's attention (what attention=xla keeps, and
    # what a run whose config.json lacks the key resumes and evaluates with).
    # Reproducible: the same command gives, byte for byte, what it gave in another process at another commit
    # (the stored reference), so a second run here would add nothing; run in this process, it also shows that
    # the arrays this process keeps from earlier tests (the bank, the environment arrays) change nothing.
    a, b = tmp_path / "a", tmp_path / "b"
    r = call("zson_jax.train", *XLA_TINY, "total_episodes=60", f"out_dir={a}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| SSNet (this run" in r.stdout and "| Random (same evaluator) |" in r.stdout
    ma, ea = read_run(a)
    assert len(ma.splitlines()) >= 2
    assert_matches_reference(a, "ssnet_reference")
    trained = (a / "eval.json").read_bytes()
    v = json.loads((a / "versions.json").read_text())
    assert "packages" in v and v["cpus"] == len(os.sched_getaffinity(0)) and "xla_flags" in v
    assert v["cpu"]["model"] and set(v["cpu"]["features"]) <= set(CPU_FEATURES)
    assert platform.machine() != "x86_64" or "avx2" in v["cpu"]["features"]  # x86-64 machines since 2013 have it
    # a second run into the same directory without resume is refused; nothing there is touched
    before = {p: p.read_bytes() for p in a.iterdir() if p.is_file()}
    assert_user_error(call("zson_jax.train", *XLA_TINY, "total_episodes=60", f"out_dir={a}"), "already holds a run")
    assert_user_error(call("zson_jax.train", *XLA_TINY, "total_episodes=60", "lr=0.002", f"out_dir={a}", "resume=true"),
                      "from a different config (lr: 0.0007 -> 0.002)")
    assert before == {p: p.read_bytes() for p in a.iterdir() if p.is_file()}
    # evaluate reproduces the run's own evaluation from its last checkpoint, byte for byte
    r = call("zson_jax.evaluate", f"run_dir={a}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (a / "eval.json").read_bytes() == trained
    # other settings write files of their own and leave the run's eval.json as it was
    own = (a / "eval.json").read_bytes()
    steps = sorted(int(c.name) for c in (a / "checkpoints").iterdir() if c.name.isdigit())
    r = call("zson_jax.evaluate", f"run_dir={a}", "seed=5", f"checkpoint={steps[0]}")
    assert r.returncode == 0, r.stderr[-2000:]
    other = json.loads((a / f"eval_checkpoint={steps[0]},seed=5.json").read_text())
    assert other["checkpoint"] == steps[0] and (a / f"episodes_checkpoint={steps[0]},seed=5.json").exists()
    assert (a / "eval.json").read_bytes() == own
    # extending the finished run gives what a run of that length from scratch gives, and config.json then
    # states the new length
    r = call("zson_jax.train", *XLA_TINY, "total_episodes=90", f"out_dir={a}", "resume=true")
    assert r.returncode == 0, r.stderr[-2000:]
    saved = json.loads((a / "config.json").read_text())
    assert saved["total_episodes"] == 90 and saved["resume"] is False
    r = call("zson_jax.train", *XLA_TINY, "total_episodes=90", f"out_dir={b}_90")
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_run(a) == read_run(Path(f"{b}_90"))


@pytest.mark.heavy(25)
def test_a_run_directory_in_use_is_refused_until_its_process_ends(tmp_path):
    from zson_jax.config import TrainConfig, parse_overrides, to_dict
    from zson_jax.run import hold_out_dir, release_out_dirs

    d = tmp_path / "run"
    args = [*XLA_TINY, "total_episodes=60", f"out_dir={d}"]
    d.mkdir()
    (d / "config.json").write_text(json.dumps(to_dict(parse_overrides(TrainConfig, args))))
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    # another process holds it as hold_out_dir does: an flock on out_dir/.lock, its pid inside
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time; fd = os.open(sys.argv[1], "
                               "os.O_RDWR | os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, str(os.getpid())"
                               ".encode()); print('held', flush=True); time.sleep(120)", str(d / ".lock")],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert_user_error(call("zson_jax.train", *args, "resume=true"),
                          f"out_dir {d} is in use by another process (pid {holder.pid})")
        assert {p.name: p.read_bytes() for p in d.iterdir() if p.name != ".lock"} == before  # nothing written
    finally:
        holder.kill()
        holder.wait()
    hold_out_dir(d)  # the kernel let go of the holder's lock with its process
    assert (d / ".lock").read_text() == str(os.getpid())
    release_out_dirs()


def test_baseline_model_trains_and_evaluates_from_the_command_line(tmp_path):
    d = tmp_path / "mj"
    r = call("zson_jax.train", *TINY, "model=mjolnir", "total_episodes=30", f"out_dir={d}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| MJOLNIR-o (this run" in r.stdout and "| MJOLNIR-o (paper) |" in r.stdout
    assert json.loads((d / "config.json").read_text())["model"] == "mjolnir"
    assert json.loads((d / "eval.json").read_text())["model"] == "mjolnir"
    r = call("zson_jax.evaluate", f"run_dir={d}", "seed=1")  # restores the model's checkpoint
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((d / "eval_seed=1.json").read_text())["model"] == "mjolnir"


@pytest.mark.heavy(22)
def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    # checkpoints every 20 updates (TINY's 2 make 65 saves, most of the test's time)
    args = [*(a for a in TINY if not a.startswith("checkpoint_every=")), "checkpoint_every=20", "total_episodes=400"]
    ref = tmp_path / "ref"
    r = call("zson_jax.train", *args, f"out_dir={ref}")
    assert r.returncode == 0, r.stderr[-3000:]
    killed = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "zson_jax.train", *args, f"out_dir={killed}"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = killed / "checkpoints"
    kill_after_checkpoint(p, ck, 40)
    assert not (killed / "eval.json").exists(), "the run finished before it could be killed"
    # an unfinished run has no own evaluation yet: its latest checkpoint's names the checkpoint
    r = call("zson_jax.evaluate", f"run_dir={killed}")
    assert r.returncode == 0, r.stderr[-2000:]
    latest = max(int(c.name) for c in ck.iterdir() if c.name.isdigit())
    assert (killed / f"eval_checkpoint={latest}.json").exists() and not (killed / "eval.json").exists()
    # as if the kill had also hit a checkpoint write: orbax's unfinished directory must be ignored
    half = ck / "9998.orbax-checkpoint-tmp-1"
    half.mkdir()
    (half / "_CHECKPOINT_METADATA").write_text("{trunc")
    # a resume that would shorten the run below what it has trained is refused, config.json untouched
    conf = (killed / "config.json").read_bytes()
    r = call("zson_jax.train", *args[:-1], "total_episodes=10", f"out_dir={killed}", "resume=true")
    assert_user_error(r, "total_episodes=10 is below the")
    assert (killed / "config.json").read_bytes() == conf
    # and a torn last line of metrics.jsonl (a kill or a full disk mid-write) does not stop the resume
    with open(killed / "metrics.jsonl", "a") as f:
        f.write('{"update": 99999, "episo')
    r = call("zson_jax.train", *args, f"out_dir={killed}", "resume=true")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed from checkpoint" in r.stderr
    assert read_run(killed) == read_run(ref)


@pytest.mark.heavy(23)
def test_resume_on_a_new_directory_with_evaluations_and_changed_run_independent_keys(tmp_path):
    """resume=true on a directory that holds nothing starts a run (`make train` passes it); a run stopped at
    100 episodes and resumed to 200 with another checkpoint_every gives the uninterrupted run, its evaluations
    during training (eval_every) included; a finished run resumed again only re-evaluates."""
    base = [*(a for a in TINY if not a.startswith("checkpoint_every=")), "eval_every=75"]
    ref, d = tmp_path / "ref", tmp_path / "d"
    # the runs that are not resumed save only their last checkpoint (checkpoint_every changes nothing else)
    once = "checkpoint_every=100000"
    assert call("zson_jax.train", *base, "total_episodes=200", once, f"out_dir={ref}").returncode == 0
    r = call("zson_jax.train", *base, "total_episodes=100", "checkpoint_every=10", f"out_dir={d}", "resume=true")
    assert r.returncode == 0 and "resumed" not in r.stderr, r.stderr[-2000:]
    r = call("zson_jax.train", *base, "total_episodes=200", "checkpoint_every=7", f"out_dir={d}", "resume=true")
    assert r.returncode == 0 and "resumed from checkpoint" in r.stderr, r.stderr[-2000:]
    metrics, ev = read_run(d)
    assert (metrics, ev) == read_run(ref)
    evals = [json.loads(m) for m in metrics.splitlines() if "eval" in json.loads(m)]
    assert len(evals) == 2 and evals[0]["episodes"] >= 75 and evals[1]["episodes"] >= 150
    updates = [json.loads(m)["update"] for m in metrics.splitlines()]
    assert updates == sorted(set(updates))  # no chunk written twice across the resume
    # eval_scenes=val+test: the same training, and at each evaluation and the end both scene sets, each in the
    # files and keys a run on one of them writes
    both = tmp_path / "both"
    assert call("zson_jax.train", *base, "total_episodes=200", "eval_scenes=val+test", once,
                f"out_dir={both}").returncode == 0
    rows = [json.loads(m) for m in (both / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows if "eval_val" in r] == [r["update"] for r in rows if "eval" in r] != []
    assert [{k: v for k, v in r.items() if k != "eval_val"} for r in rows] == [json.loads(m) for m in metrics.splitlines()]
    assert (both / "eval.json").read_bytes() == (ref / "eval.json").read_bytes()
    val = json.loads((both / "eval_scenes=val.json").read_text())
    eps = json.loads((both / "episodes_scenes=val.json").read_text())
    assert val["unseen"]["L>=1"]["episodes"] + val["seen"]["L>=1"]["episodes"] == len(eps["scene"]) > 0
    assert (both / "eval_random_scenes=val.json").exists() and (both / "episodes.json").exists()
    # the finished run, its evaluation lost (a kill during it): resume=true evaluates again, same bytes
    own = (d / "eval.json").read_bytes()
    (d / "eval.json").unlink()
    r = call("zson_jax.train", *base, "total_episodes=200", once, f"out_dir={d}", "resume=true")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (d / "eval.json").read_bytes() == own and (d / "metrics.jsonl").read_text() == metrics


def test_nan_in_training_stops_with_last_good_checkpoint(tmp_path):
    d = tmp_path / "nan"
    r = call("zson_jax.train", *TINY, "total_episodes=400", "lr=1e30", f"out_dir={d}")
    assert_user_error(r, "NaN or inf in training at update")
    assert not (d / "eval.json").exists()
    first, kept = re.search(r"at update (\d+)\.\.\d+; stopped, the last good checkpoint \((\d+)\)", r.stderr).groups()
    # The checkpoint the message names was saved, it is the update before the failure, and it is finite.
    from zson_jax.config import parse_overrides, TrainConfig
    from zson_jax.run import Checkpoints, Experiment

    ck = Checkpoints(d / "checkpoints")
    assert ck.mngr.all_steps() == [int(kept)] and int(kept) == int(first) - 1
    ex = Experiment(parse_overrides(TrainConfig, [*TINY, "lr=1e30"]))
    template = jax.jit(ex.init)(jax.random.PRNGKey(0), ex.hp, ex.env_params)
    step, state, host = ck.restore(template, {"updates": 0, "episodes": 0, "env_steps": 0})
    assert step == int(kept) and host["updates"] == int(kept)
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(state.params)))
    metrics = (d / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(m)["update"] for m in metrics][-1:] == ([int(kept)] if int(kept) else [])


@pytest.mark.heavy(15)
def test_bench_prints_one_json_line():
    # TINY's split and sizes: its training program and evaluator are the command-line tests' own
    r = call("zson_jax.bench", "split=18_4", "num_envs=4", "rollout_steps=5", "updates_per_call=2",
             "env_steps_per_call=10", "repeats=1", "matmul_size=256", "eval_episodes_per_room=2")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("env_sps", "train_sps", "num_envs", "rollout_steps", "compile_s", "peak_rss_mb", "flops_per_step",
              "matmul_gflops", "matmul_bf16_gflops", "mfu", "mfu_bf16", "eval_episodes_per_s", "eval_compile_s"):
        assert k in out and out[k] >= 0, k
    assert out["num_envs"] == 4 and out["flops_per_step"] > 1e6  # an LSTM 512 forward alone is ~4 MFLOP
    assert out["eval_episodes"] == 16 and out["eval_episodes_per_s"] > 0  # 2 per room type and group
    assert 1 <= out["eval_steps"] <= 200  # the loop's steps: the list's longest episode
    assert out["observe"] == "kernel"  # auto takes the kernel here (a compiler is installed)
    assert_user_error(call("zson_jax.bench", "num_envs=x"), "expected a value of type int")


def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    d = tmp_path / "int"
    p = subprocess.Popen([sys.executable, "-m", "zson_jax.train", *TINY, "total_episodes=100000", f"out_dir={d}"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not ((d / "metrics.jsonl").exists() and (d / "metrics.jsonl").read_text()):
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "interrupted: checkpoint" in err and "Traceback" not in err, err[-2000:]
    saved = int(err.split("interrupted: checkpoint ")[1].split()[0])
    steps = [int(c.name) for c in (d / "checkpoints").iterdir() if c.name.isdigit()]
    assert saved in steps and saved == json.loads((d / "metrics.jsonl").read_text().splitlines()[-1])["update"]


def test_ctrl_c_during_set_up_exits_cleanly(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "zson_jax.train", *TINY, f"out_dir={tmp_path / 'early'}"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(3)  # imports, bank load or compilation: before or at the very start of the training loop
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert "interrupted" in err.strip().splitlines()[-1]


def test_observe_kernel_without_a_compiler_is_one_error_line(tmp_path):
    env = {"CXX": str(tmp_path / "no-such-c++"), "ZSON_CACHE": str(tmp_path / "cache")}
    assert_user_error(run("zson_jax.train", *TINY, "observe=kernel", f"out_dir={tmp_path / 'r'}", env=env),
                      "observe=kernel: the observation kernel is unavailable (no C++ compiler")
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_run_from_before_the_added_keys_resumes(tmp_path):
    """A run whose config.json predates keys added since (hide_target, the learning-rate schedule, the entropy
    floor, shuffle_rows: tests/data/ssnet_reference lacks them all) resumes under the same settings, as each
    key's legacy value is what the run computed; one changed key is still refused."""
    from zson_jax.config import LEGACY_DEFAULTS, TrainConfig, parse_overrides
    from zson_jax.errors import UserError
    from zson_jax.run import check_out_dir

    saved = json.loads((REFERENCE / "ssnet_reference" / "config.json").read_text())
    assert not {"hide_target", "lr_final_scale", "entropy_floor", "shuffle_rows"} & set(saved)
    (tmp_path / "config.json").write_text(json.dumps({**saved, "out_dir": str(tmp_path)}))
    args = [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in saved.items()
            if k not in ("out_dir", "resume", "preset")]
    same = parse_overrides(TrainConfig, args + [f"out_dir={tmp_path}", "resume=true"]
                           + [f"{k}={v}" for k, v in LEGACY_DEFAULTS.items() if k not in saved])
    assert check_out_dir(same)["shuffle_rows"] == 0.0
    with pytest.raises(UserError, match=r"shuffle_rows: 0.0 -> 1.0"):
        check_out_dir(parse_overrides(TrainConfig, args + [f"out_dir={tmp_path}", "resume=true", "shuffle_rows=1"]
                                      + [f"{k}={v}" for k, v in LEGACY_DEFAULTS.items()
                                         if k not in saved and k != "shuffle_rows"]))


def test_checkpoint_from_before_an_added_field_restores(tmp_path):
    """A checkpoint written before the environment state gained `hidden`, `shuffle` and `vtarget` and the runner its
    episode count (run.ADDED_FIELDS) restores, those from the template (no hidden, shuffled or vocabulary-target
    episode; into an abstract template, -1 for vtarget), the count from the host's,
    every other leaf as saved; a checkpoint of another shape, or one whose files are damaged or missing, is still
    refused with one error."""
    from flax import serialization

    from zson_jax.config import parse_overrides, TrainConfig
    from zson_jax.errors import UserError
    from zson_jax.run import Checkpoints, Experiment, abstract_runner

    ex = Experiment(parse_overrides(TrainConfig, TINY))
    runner = jax.jit(ex.init)(jax.random.PRNGKey(1), ex.hp, ex.env_params)
    old = serialization.to_state_dict(runner)
    del old["env_state"]["hidden"], old["env_state"]["shuffle"], old["env_state"]["vtarget"], old["episodes"]
    ck = Checkpoints(tmp_path / "checkpoints")
    host = {"updates": np.asarray(3), "episodes": np.asarray(7), "env_steps": np.asarray(60)}
    ck.mngr.save(3, args=ck.ocp.args.StandardSave({"runner": old, "host": host}))
    ck.mngr.wait_until_finished()
    template = jax.jit(ex.init)(jax.random.PRNGKey(2), ex.hp, ex.env_params)  # other values, same shapes
    step, state, h = ck.restore(template, {"updates": 0, "episodes": 0, "env_steps": 0})
    assert step == 3 and h == {"updates": 3, "episodes": 7, "env_steps": 60}
    assert not np.asarray(state.env_state.hidden).any() and int(state.episodes) == 7
    assert not np.asarray(state.env_state.shuffle).any() and (np.asarray(state.env_state.vtarget) == -1).all()
    for a, b in zip(jax.tree.leaves(jax.device_get(state.replace(episodes=runner.episodes))),
                    jax.tree.leaves(jax.device_get(runner))):
        np.testing.assert_array_equal(a, b)
    # the same into the runner's shapes alone (what evaluate and visualize restore into): the same state
    _, abstract, _ = ck.restore(abstract_runner(ex), {"updates": 0, "episodes": 0, "env_steps": 0})
    for a, b in zip(jax.tree.leaves(jax.device_get(abstract)), jax.tree.leaves(jax.device_get(state))):
        np.testing.assert_array_equal(a, b)
    other = jax.jit(Experiment(parse_overrides(TrainConfig, [*TINY, "num_envs=2"])).init)(
        jax.random.PRNGKey(2), ex.hp, ex.env_params)
    with pytest.raises(UserError, match=r"cannot be restored into this config \(runner/.*: saved float32\[4, .*, "
                                        r"this config float32\[2, "):
        ck.restore(other, {"updates": 0, "episodes": 0, "env_steps": 0})
    # refused from the saved shapes before any array is read: a read refused mid-way leaves orbax's reads in
    # flight, whose callbacks print hundreds of lines of asyncio tracebacks at exit
    ck.mngr.restore = lambda *a, **k: pytest.fail("a mismatched checkpoint was read")
    with pytest.raises(UserError, match="saved float32.4, "):
        ck.restore(other, {"updates": 0, "episodes": 0, "env_steps": 0})
    del ck.mngr.restore
    # a copy that left out the largest array file (as a machine move did): named, with the way back
    ck.save(4, state, {"updates": 4, "episodes": 8, "env_steps": 80})
    max((tmp_path / "checkpoints" / "4").rglob("d/*"), key=lambda f: f.stat().st_size).unlink()
    with pytest.raises(UserError, match=r"checkpoint 4 cannot be restored into this config \(its array files are "
                                        r"missing or damaged: .*; move .*checkpoints/4 away to resume from "
                                        r"checkpoint 3\)$"):
        ck.restore(template, {"updates": 0, "episodes": 0, "env_steps": 0})
    (tmp_path / "checkpoints" / "3" / "default" / "_METADATA").write_text("damaged")
    with pytest.raises(UserError, match="checkpoint 3 cannot be restored into this config .its metadata is unre"):
        ck.restore(template, {"updates": 0, "episodes": 0, "env_steps": 0}, step=3)


def test_a_full_disk_then_a_damaged_checkpoint_end_in_one_line_and_the_run_resumes_to_the_reference(tmp_path,
                                                                                                   monkeypatch):
    """The faults of a long campaign: a checkpoint write that runs out of space (orbax's writer as TensorStore fails
    it, its partial directory left behind) stops the run with one line naming it and what to do, the partial
    directory removed; `evaluate` of a checkpoint whose array file was then truncated is one line and no orbax noise
    at exit (its own process); a resume falls back to the newest intact checkpoint, says so on one line, and ends
    with the stored reference's files, as if nothing had happened."""
    import orbax.checkpoint as ocp

    d = tmp_path / "run"
    args = [*(a for a in XLA_TINY if not a.startswith("checkpoint_every=")), "checkpoint_every=4",
            "total_episodes=60", f"out_dir={d}"]
    real, saves = ocp.CheckpointManager.save, []

    def full_disk(self, step, *a, **k):
        saves.append(step)
        if len(saves) == 4:
            (d / "checkpoints" / f"{step}.orbax-checkpoint-tmp-0").mkdir()
            raise ValueError(f'RESOURCE_EXHAUSTED: Error writing "runner.params" in OCDBT database: Failed to write '
                             f'10874880 bytes to file 11: No space left on device [os_error_code=\'28\']')
        return real(self, step, *a, **k)

    monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
    r = call("zson_jax.train", *args)
    assert_user_error(r, f"writing checkpoint {saves[-1]} in {d / 'checkpoints'} failed: no space left on its device;"
                         f" free some space, then rerun with resume=true (it continues from checkpoint {saves[-2]})")
    monkeypatch.setattr(ocp.CheckpointManager, "save", real)
    ck = d / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == sorted(str(s) for s in saves[1:3])  # two kept, no partial one
    latest = ck / str(saves[2])
    victim = max((p for p in latest.rglob("*") if p.is_file() and "ocdbt" in str(p)), key=lambda p: p.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    r = run("zson_jax.evaluate", f"run_dir={d}")
    assert_user_error(r, f"checkpoint {saves[2]} cannot be restored into this config (its array files are missing or "
                         f"damaged")
    r = call("zson_jax.train", *args, "resume=true")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"checkpoint {saves[2]} is damaged" in r.stderr and f"resuming from checkpoint {saves[1]} instead" in r.stderr
    assert_matches_reference(d, "ssnet_reference")
