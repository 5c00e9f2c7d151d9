"""Data-parallel training over a 2-device CPU mesh gives the single-device result (float tolerance)."""

import os
import subprocess
import sys
import textwrap

import pytest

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


@pytest.mark.heavy(25)
def test_two_device_data_parallel_matches_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=500)
    assert r.returncode == 0 and "SHARDED_OK" in r.stdout, r.stderr[-3000:]

