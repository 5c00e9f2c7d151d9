"""Property tests of the environment on the real bank: any action sequence keeps every invariant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zson_jax import env as E
from zson_jax.vocab import parse_split

MAX_STEPS = 30


@pytest.fixture(scope="module")
def world(bank):
    b, _ = bank
    split = parse_split("14_8")
    cfg = E.EnvConfig(num_rows=len(split.rows), max_steps=MAX_STEPS)
    p = E.make_params(b, split, partial_reward_scale=1.0)
    reset = jax.jit(lambda k: E.reset(cfg, p, k))
    step = jax.jit(lambda s, a, k: E.step(cfg, p, s, a, k))
    return b, p, reset, step


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), actions=st.lists(st.integers(0, 5), min_size=1, max_size=70))
def test_any_action_sequence_keeps_invariants(world, seed, actions):
    b, p, reset, step = world
    key = jax.random.PRNGKey(seed)
    state, obs = reset(key)
    offset, num_poses = np.asarray(b.pose_offset), np.asarray(b.num_poses)
    success_bits = np.asarray(b.success)
    for i, a in enumerate(actions):
        prev = jax.device_get(state)
        state, obs, reward, done, info = step(state, jnp.int32(a), jax.random.fold_in(key, i))
        s, o, r = jax.device_get(state), np.asarray(obs), float(reward)
        sc = int(s.scene)
        assert offset[sc] <= int(s.pose) < offset[sc] + num_poses[sc]  # the pose stays in its scene's graph
        assert int(s.pose) % 2 == 0 or int(s.t) > 0  # episodes start at horizon 0
        assert np.isfinite(o).all() and o.shape == (93, 5)
        assert set(np.unique(o[:, 0])) <= {0.0, 1.0}
        assert (o[:, 1:4] >= 0).all() and (o[:, 1:4] <= 1).all() and (np.abs(o[:, 4]) <= 1 + 1e-6).all()
        assert -0.01 - 1e-6 <= r <= 5.0
        assert 1 <= int(info["length"]) <= MAX_STEPS and int(s.t) <= MAX_STEPS
        if bool(info["success"]):
            assert a == 5 and (success_bits[int(prev.pose)] >> int(prev.target)) & 1
            assert r == 5.0
        if a == 5:
            assert bool(done) and bool(info["terminated"])
        if bool(done):
            assert int(s.t) == 0 and float(s.cs_max) == 0.0  # auto-reset
        else:
            assert int(s.t) == int(prev.t) + 1 and float(s.cs_max) >= float(prev.cs_max)
