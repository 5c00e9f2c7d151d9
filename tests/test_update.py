"""The A2C update against a reference written step by step here: the same rollout replayed in Python, GAE with
the truncation bootstrap in numpy, the loss in numpy; and one update lowers the loss on its own batch."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zson_jax import env as E
from zson_jax import learning as Lr
from zson_jax.vocab import parse_split

N, T = 16, 4
GAMMA, TAU, VC, EC = 0.99, 0.95, 0.5, 0.01


pytestmark = pytest.mark.xdist_group("update")  # one worker builds the module's fixture (--dist loadgroup)


@pytest.fixture(scope="module")
def setup(bank):
    b, _ = bank
    split = parse_split("18_4")
    ep = E.make_params(b, split)
    # Episodes of at most T steps: some are truncated inside a rollout once Done has shifted their starts.
    static = Lr.StaticConfig(env=E.EnvConfig(num_rows=len(split.rows), max_steps=T), num_envs=N, rollout_steps=T)
    init, update, _, _, model = Lr.make_train(static)
    hp = Lr.HParams.make(lr=1e-3, entropy_coef=EC, value_coef=VC, gamma=GAMMA, gae_tau=TAU)
    update = jax.jit(update)
    r = jax.jit(init)(jax.random.PRNGKey(4), hp, ep)  # one program, where an eager init compiles some hundred
    for _ in range(3):  # desynchronise the episodes
        r, _ = update(r, hp, ep)
    return static, ep, model, hp, update, r


def replay(static, ep, model, r):
    """The rollout of `update` replayed in Python from the same runner (same key splits), recording what the
    loss needs, V of each pre-reset observation included."""
    ecfg = Lr.model_env(static.env, static.spec)
    params, ctx = r.params, ep.extra
    prepared = model.apply(params, ctx, method="prepare")
    apply = jax.jit(lambda c, o, pp: model.apply(params, c, o, pp, ctx, prepared))
    step = jax.jit(jax.vmap(E.step, in_axes=(None, None, 0, 0, 0, None)), static_argnums=(0, 5))
    carry, obs, first, probs, state, key = r.carry, r.obs, r.first, r.prev_probs, r.env_state, r.key
    rec = {k: [] for k in ("logits", "value", "action", "reward", "done", "terminated", "truncated", "v_term",
                           "obs", "first", "prev_probs")}
    carry0 = carry
    for _ in range(T):
        key, k_act, k_env = jax.random.split(key, 3)
        c_in, pp_in = Lr.reset_where(first, (carry, probs))
        carry, logits, value = apply(c_in, obs, pp_in)
        action = jax.random.categorical(k_act, logits)
        probs = jax.nn.softmax(logits)
        state, obs_next, reward, done, info = step(ecfg, ep, state, action, E.reset_words(k_env, N), True)
        _, _, v_term = apply(carry, info["terminal_obs"], probs)
        for k, v in (("logits", logits), ("value", value), ("action", action), ("reward", reward), ("done", done),
                     ("terminated", info["terminated"]), ("truncated", info["truncated"]), ("v_term", v_term),
                     ("obs", obs), ("first", first), ("prev_probs", pp_in)):
            rec[k].append(np.asarray(v))
        obs, first = obs_next, done
    c_in, pp_in = Lr.reset_where(first, (carry, probs))
    _, _, last_value = apply(c_in, obs, pp_in)
    out = {k: np.stack(v) for k, v in rec.items()}
    out["last_value"], out["carry0"] = np.asarray(last_value), carry0
    return out


def numpy_targets(rec):
    """GAE(gamma, tau) in numpy: V of the next state after a continuing step, V of the pre-reset observation
    after a truncated one (the episode did not end, the step limit cut it), 0 after Done."""
    V = rec["value"].astype(np.float64)
    nxt = np.zeros_like(V)
    for t in range(T):
        following = V[t + 1] if t + 1 < T else rec["last_value"]
        nxt[t] = np.where(rec["truncated"][t], rec["v_term"][t], np.where(rec["terminated"][t], 0.0, following))
    adv = np.zeros_like(V)
    acc = np.zeros(N)
    for t in reversed(range(T)):
        delta = rec["reward"][t] + GAMMA * nxt[t] - V[t]
        acc = delta + GAMMA * TAU * (1.0 - rec["done"][t]) * acc
        adv[t] = acc
    return adv, adv + V


def numpy_loss(logits, values, actions, adv, ret):
    lg = logits.astype(np.float64)
    logp = lg - lg.max(-1, keepdims=True)
    logp -= np.log(np.exp(logp).sum(-1, keepdims=True))
    pg = -np.mean(np.take_along_axis(logp, actions[..., None], -1)[..., 0] * adv)
    vl = 0.5 * np.mean((ret - values) ** 2)
    ent = np.mean(-(np.exp(logp) * logp).sum(-1))
    return pg + VC * vl - EC * ent, pg, vl, ent


def test_update_loss_and_truncation_bootstrap_against_numpy(setup):
    static, ep, model, hp, update, r = setup
    rec = replay(static, ep, model, r)
    trunc_inside = rec["truncated"][:-1].any()
    assert trunc_inside and rec["terminated"].any(), "the rollout must hold a truncation before its end and a Done"
    # the bootstrap matters here: V of the pre-reset observation differs from V of the next episode's start
    t, n = np.argwhere(rec["truncated"][:-1])[0]
    assert abs(rec["v_term"][t, n] - rec["value"][t + 1, n]) > 1e-4
    adv, ret = numpy_targets(rec)
    loss, pg, vl, ent = numpy_loss(rec["logits"], rec["value"], rec["action"], adv, ret)
    r2, m = update(r, hp, ep)
    np.testing.assert_allclose([float(m["loss"]), float(m["policy_loss"]), float(m["value_loss"]),
                                float(m["entropy"])], [loss, pg, vl, ent], rtol=2e-4, atol=1e-6)
    # the update ran the same rollout: its counters agree with the replay's
    assert float(m["episodes"]) == rec["done"].sum()
    assert float(m["reward"]) == pytest.approx(rec["reward"].sum(), rel=1e-5)


def test_one_update_lowers_the_loss_on_its_own_batch(setup):
    """The direction of learning: the loss of the update's own rollout (inputs, actions, advantages and
    returns held fixed) is lower with the new parameters than with the old ones."""
    static, ep, model, hp, update, r = setup
    rec = replay(static, ep, model, r)
    adv, ret = numpy_targets(rec)
    ctx = ep.extra

    def fixed_batch_loss(params):
        prepared = model.apply(params, ctx, method="prepare")

        def body(carry, x):
            obs, first, pp, action = x
            carry = Lr.reset_where(first, carry)
            carry, logits, value = model.apply(params, carry, obs, pp, ctx, prepared)
            return carry, (logits, value)

        xs = (jnp.asarray(rec["obs"]), jnp.asarray(rec["first"]), jnp.asarray(rec["prev_probs"]),
              jnp.asarray(rec["action"]))
        _, (logits, values) = jax.lax.scan(body, rec["carry0"], xs)
        return Lr.a2c_loss(logits, values, jnp.asarray(rec["action"]), jnp.asarray(adv, jnp.float32),
                           jnp.asarray(ret, jnp.float32), VC, EC)[0]

    before = float(jax.jit(fixed_batch_loss)(r.params))
    r2, m = update(r, hp, ep)
    after = float(jax.jit(fixed_batch_loss)(r2.params))
    assert before == pytest.approx(float(m["loss"]), rel=2e-4)  # the same batch the update saw
    chex.assert_trees_all_equal_shapes(r.params, r2.params)
    assert after < before - 1e-4, (before, after)
