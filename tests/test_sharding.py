"""Data-parallel training over a 2-device CPU mesh gives the single-device result (float tolerance)."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    assert len(jax.devices()) == 2, jax.devices()
    from zson_jax.scenes import load_bank
    from zson_jax import env as E, learning as Lr
    from zson_jax.vocab import parse_split
    bank, _ = load_bank()
    split = parse_split("18_4")
    ep = E.make_params(bank, split)
    # observe="xla" as train uses for devices > 1 (GSPMD would gather the kernel's batch)
    static = Lr.StaticConfig(env=E.EnvConfig(num_rows=len(split.rows), observe="xla"), num_envs=8, rollout_steps=5,
                             updates_per_call=3)
    init, update, chunk, train, _ = Lr.make_train(static)
    hp = Lr.HParams.make(lr=1e-3)
    r0 = jax.jit(init)(jax.random.PRNGKey(0), hp, ep)
    single, m1 = jax.jit(chunk)(r0, hp, ep)
    sharded_in = Lr.shard_runner(r0, Lr.data_mesh(2))
    assert len(sharded_in.obs.sharding.device_set) == 2
    sharded, m2 = jax.jit(chunk)(sharded_in, hp, ep)
    assert len(sharded.env_state.pose.sharding.device_set) == 2
    np.testing.assert_array_equal(np.asarray(single.env_state.pose), np.asarray(sharded.env_state.pose))
    for a, b in zip(jax.tree.leaves(single.params), jax.tree.leaves(sharded.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    for k in m1:
        np.testing.assert_allclose(float(m1[k]), float(m2[k]), rtol=1e-4, atol=1e-6)
    print("SHARDED_OK")
""")


def test_two_device_data_parallel_matches_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=500)
    assert r.returncode == 0 and "SHARDED_OK" in r.stdout, r.stderr[-3000:]


CLI_SCRIPT = textwrap.dedent("""
    import contextlib, io, json, signal, sys
    from pathlib import Path
    import jax
    assert len(jax.devices()) == 2, jax.devices()
    from zson_jax import train
    TINY = ["split=18_4", "num_envs=4", "rollout_steps=5", "updates_per_call=2", "checkpoint_every=10",
            "eval_episodes_per_room=2"]
    out = Path(sys.argv[1])
    def call(*args):
        o, e = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
            code = train.main(list(args))
        signal.signal(signal.SIGINT, signal.default_int_handler)
        return code, e.getvalue()
    def read(d):
        return (d / "metrics.jsonl").read_text(), (d / "eval.json").read_text()
    res = {}
    res["straight"] = call(*TINY, "devices=2", "total_episodes=200", f"out_dir={out / 'a'}")[0]
    res["first"] = call(*TINY, "devices=2", "total_episodes=100", f"out_dir={out / 'b'}")[0]
    code, err = call(*TINY, "devices=2", "total_episodes=200", f"out_dir={out / 'b'}", "resume=true")
    res["resumed"] = code, "resumed from checkpoint" in err
    res["equal"] = read(out / "a") == read(out / "b")
    res["one_device"] = call(*TINY, "total_episodes=200", f"out_dir={out / 'c'}")[0]
    res["differs_from_one_device"] = read(out / "a")[0] != read(out / "c")[0]
    res["devices=3"] = call(*TINY, "devices=3", f"out_dir={out / 'd'}")
    res["num_envs=5"] = call(*TINY, "devices=2", "num_envs=5", f"out_dir={out / 'e'}")
    print("RESULT " + json.dumps(res))
""")


def test_command_line_devices_2_resumes_exactly_and_refuses_bad_device_counts(tmp_path):
    """`train devices=2` on two forced host devices: a run resumed after a restore (re-sharded) equals the
    uninterrupted one, bit for bit; impossible device counts are one error line each."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", CLI_SCRIPT, str(tmp_path)], capture_output=True, text=True, env=env,
                       timeout=500)
    assert r.returncode == 0 and "RESULT " in r.stdout, r.stderr[-3000:]
    import json

    res = json.loads(r.stdout.split("RESULT ", 1)[1])
    assert res["straight"] == 0 and res["first"] == 0 and res["resumed"] == [0, True] and res["one_device"] == 0
    assert res["equal"]
    # the sharded run is its own program (the XLA observation path, all-reduced gradients), not the one-device one
    assert res["differs_from_one_device"]
    code, err = res["devices=3"]
    assert code == 2 and err.strip() == "error: devices=3: this machine has 2 device(s)", err
    code, err = res["num_envs=5"]
    assert code == 2 and err.strip() == "error: num_envs=5 does not split evenly over 2 devices", err
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()
