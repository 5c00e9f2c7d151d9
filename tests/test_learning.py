"""A2C pieces against numpy references and the LSTM reset (tests/test_sweep.py checks vmapped members against
runs alone)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import randn

from zson_jax import env as E
from zson_jax import learning as Lr
from zson_jax.models import ModelOptions
from zson_jax.models.layers import lstm_carry
from zson_jax.models.layers import attend, bf16_matmul, bf16_tap, lstm_gates, pack_bf16, unpack_bf16
from zson_jax.models.ssnet import SSNet
from zson_jax.vocab import parse_split


def test_gae_against_numpy_loop():
    rng = np.random.default_rng(0)
    T, N, gamma, tau = 7, 3, 0.9, 0.8
    r, v = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    v_last, v_term = rng.normal(size=N), rng.normal(size=(T, N))
    term = np.zeros((T, N), bool)
    trunc = np.zeros((T, N), bool)
    term[2, 0] = True
    trunc[4, 1] = True
    done = term | trunc
    following = np.concatenate([v[1:], v_last[None]])
    nv = np.where(trunc, v_term, np.where(term, 0.0, following))
    adv, ret = Lr.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(done), gamma, tau)
    ref = np.zeros((T, N))
    for n in range(N):
        a = 0.0
        for t in reversed(range(T)):
            if term[t, n]:
                nxt, a = 0.0, 0.0
            elif trunc[t, n]:
                nxt, a = v_term[t, n], 0.0  # bootstrap from the truncated state, cut the recursion
            else:
                nxt = v[t + 1, n] if t + 1 < T else v_last[n]
            a = r[t, n] + gamma * nxt - v[t, n] + gamma * tau * a
            ref[t, n] = a
    np.testing.assert_allclose(adv, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, ref + v, rtol=1e-5, atol=1e-6)
    # tau = 1, no episode ends: returns are discounted reward sums bootstrapped by V(s_T)
    adv1, ret1 = Lr.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(following), jnp.zeros((T, N), bool), gamma, 1.0)
    mc = np.array([sum(gamma ** (k - t) * r[k] for k in range(t, T)) + gamma ** (T - t) * v_last for t in range(T)])
    np.testing.assert_allclose(ret1, mc, rtol=1e-5, atol=1e-5)


def test_lstm_carry_reset_on_first():
    model = SSNet()
    B, n = 3, 7
    obs = randn(0, (B, n, 5))
    params = model.init(jax.random.PRNGKey(1), lstm_carry(B), obs, jnp.zeros((B, 6)))
    carry = jax.tree.map(lambda x: x + 1.0, lstm_carry(B))
    probs = jnp.full((B, 6), 1 / 6)
    first = jnp.array([True, False, True])
    c_reset, pp = Lr.reset_where(first, (carry, probs))
    chex.assert_trees_all_equal_shapes(c_reset, carry)
    for i in range(B):
        want = 0.0 if first[i] else 1.0
        assert (c_reset[0][i] == want).all() and (c_reset[1][i] == want).all()
        assert (pp[i] == (0.0 if first[i] else 1 / 6)).all()
    _, logits_a, _ = model.apply(params, c_reset, obs, pp)
    _, logits_b, _ = model.apply(params, lstm_carry(B), obs, jnp.zeros((B, 6)))
    np.testing.assert_allclose(logits_a[0], logits_b[0], atol=1e-6)  # a reset row equals a fresh start
    assert not np.allclose(logits_a[1], logits_b[1])


def test_ssnet_attention_matches_numpy():
    model = SSNet()
    B, n = 2, 4
    obs = randn(3, (B, n, 5))
    params = model.init(jax.random.PRNGKey(4), lstm_carry(B), obs, jnp.zeros((B, 6)))
    p = jax.tree.map(np.asarray, params["params"])
    o = np.asarray(obs)
    q, k, v = o @ p["query"]["kernel"], o @ p["key"]["kernel"], o @ p["value"]["kernel"]
    s = q @ k.transpose(0, 2, 1)
    a = np.exp(s - s.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    x = np.concatenate([(a @ v).reshape(B, -1), np.zeros((B, 6))], -1)
    assert p["lstm"]["kernel"].shape == (5 * n + 6 + 512, 4 * 512)
    carry, logits, value = model.apply(params, lstm_carry(B), obs, jnp.zeros((B, 6)))
    chex.assert_shape([logits, value], [(B, 6), (B,)])
    z = np.concatenate([x, np.zeros((B, 512))], -1) @ p["lstm"]["kernel"] + p["lstm"]["bias"]
    i, f, g, o = np.split(z, 4, -1)
    sig = lambda u: 1 / (1 + np.exp(-u))  # noqa: E731
    c = sig(i) * np.tanh(g)  # c0 = 0
    np.testing.assert_allclose(carry[0], c, atol=1e-5)
    np.testing.assert_allclose(carry[1], sig(o) * np.tanh(c), atol=1e-5)


@pytest.fixture(scope="module")
def small(bank):
    b, _ = bank
    split = parse_split("18_4")
    ep = E.make_params(b, split)
    static = Lr.StaticConfig(env=E.EnvConfig(num_rows=len(split.rows)), num_envs=4, rollout_steps=5)
    return static, ep


@pytest.fixture(scope="module")
def small_update(small):
    """The small config's jitted update and a runner at its start: one compile for the tests that take them (the
    hyperparameters are traced, so other values reuse it). The init jitted: the command-line tests' program (the
    suite's compilation cache), where an eager init compiles some hundred small programs."""
    static, ep = small
    init, update, _, _, _ = Lr.make_train(static)
    return jax.jit(update), jax.jit(init)(jax.random.PRNGKey(0), Lr.HParams.make(), ep), ep


def test_update_shapes_and_finite(small_update):
    update, r, ep = small_update
    chex.assert_shape(r.obs, (4, 97, 5))
    r2, m = update(r, Lr.HParams.make(), ep)
    assert set(Lr.METRIC_KEYS) <= set(m)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert int(r2.updates) == 1 and float(m["steps"]) == 20


def test_counted_flops_match_xla_cost_analysis():
    from zson_jax.models.ssnet import forward_flops

    n, B = 93, 8
    model = SSNet()
    args = (lstm_carry(B), jnp.zeros((B, n, 5)), jnp.zeros((B, 6)))
    params = model.init(jax.random.PRNGKey(0), *args)
    cost = jax.jit(model.apply).lower(params, *args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    assert cost["flops"] == pytest.approx(B * forward_flops(ModelOptions(num_rows=n)), rel=0.05)


def test_a2c_loss_against_numpy():
    rng = np.random.default_rng(5)
    T, N = 4, 3
    logits, values = rng.normal(size=(T, N, 6)), rng.normal(size=(T, N))
    actions, adv, ret = rng.integers(0, 6, (T, N)), rng.normal(size=(T, N)), rng.normal(size=(T, N))
    loss, (pg, vl, ent) = Lr.a2c_loss(jnp.asarray(logits), jnp.asarray(values), jnp.asarray(actions),
                                      jnp.asarray(adv), jnp.asarray(ret), 0.5, 0.01)
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    ref_pg = -np.mean(np.log(p[np.arange(T)[:, None], np.arange(N)[None], actions]) * adv)
    ref_vl = 0.5 * np.mean((ret - values) ** 2)
    ref_ent = np.mean(-(p * np.log(p)).sum(-1))
    np.testing.assert_allclose([pg, vl, ent], [ref_pg, ref_vl, ref_ent], rtol=1e-5)
    np.testing.assert_allclose(loss, ref_pg + 0.5 * ref_vl - 0.01 * ref_ent, rtol=1e-5)
    # the policy gradient pushes log pi(a) along A: d loss / d logits = -(onehot(a) - p) A / (T N) + ...
    g = jax.grad(lambda lg: Lr.a2c_loss(lg, jnp.asarray(values), jnp.asarray(actions), jnp.asarray(adv),
                                        jnp.asarray(ret), 0.5, 0.0)[0])(jnp.asarray(logits))
    onehot = np.eye(6)[actions]
    np.testing.assert_allclose(g, -(onehot - p) * adv[..., None] / (T * N), rtol=1e-4, atol=1e-7)


def test_entropy_floor_raises_the_bonus_below_it_only():
    """entropy_floor: under it the loss and its gradient are those of entropy_coef + entropy_floor_coef; over it
    (and at the default 0) those of entropy_coef alone, to the bit."""
    rng = np.random.default_rng(7)
    T, N = 4, 3
    args = [jnp.asarray(a) for a in (rng.normal(size=(T, N, 6)), rng.normal(size=(T, N)), rng.integers(0, 6, (T, N)),
                                     rng.normal(size=(T, N)), rng.normal(size=(T, N)))]
    loss = lambda lg, *hp: Lr.a2c_loss(lg, *args[1:], 0.5, *hp)  # noqa: E731
    ent = float(loss(args[0], 0.01)[1][2])
    grad = lambda *hp: jax.grad(lambda lg: loss(lg, *hp)[0])(args[0])  # noqa: E731
    plain, raised = grad(0.01), grad(0.01 + 0.2)
    chex.assert_trees_all_equal(grad(0.01, 0.0, 0.2), plain)
    chex.assert_trees_all_equal(grad(0.01, ent - 0.1, 0.2), plain)
    chex.assert_trees_all_close(grad(0.01, ent + 0.1, 0.2), raised, rtol=1e-6)
    assert float(jnp.abs(raised - plain).max()) > 1e-4  # the two weights give different gradients
    np.testing.assert_allclose(loss(args[0], 0.01, ent + 0.1, 0.2)[0], loss(args[0], 0.21)[0], rtol=1e-6)


def test_stop_loss_against_numpy_and_neutral_at_zero(small, small_update):
    """stop_loss is the cross-entropy of Done's probability against in_view; at stop_loss_coef 0 the A2C loss and its
    gradient are those without it to the bit; in the program with the loss (StaticConfig.stop_loss, which
    run.static_config turns on for a positive weight) a positive weight changes the parameters."""
    rng = np.random.default_rng(11)
    T, N = 4, 3
    args = [jnp.asarray(a) for a in (rng.normal(size=(T, N, 6)), rng.normal(size=(T, N)), rng.integers(0, 6, (T, N)),
                                     rng.normal(size=(T, N)), rng.normal(size=(T, N)))]
    in_view = jnp.asarray(rng.random((T, N)) < 0.5)
    p = np.asarray(jax.nn.softmax(args[0]))[..., 5]
    y = np.asarray(in_view, float)
    ref = -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))
    np.testing.assert_allclose(Lr.stop_loss(jax.nn.log_softmax(args[0]), in_view), ref, rtol=1e-5)
    ref4 = -np.mean(y * np.log(p) + 4.0 * (1 - y) * np.log(1 - p))  # out-of-view steps weighing 4
    np.testing.assert_allclose(Lr.stop_loss(jax.nn.log_softmax(args[0]), in_view, 4.0), ref4, rtol=1e-5)
    loss = lambda lg, *extra: Lr.a2c_loss(lg, *args[1:], 0.5, 0.01, 0.0, 0.0, *extra)[0]  # noqa: E731
    chex.assert_trees_all_equal(jax.grad(loss)(args[0], in_view, 0.0), jax.grad(loss)(args[0]))
    np.testing.assert_allclose(loss(args[0], in_view, 2.0) - loss(args[0]), 2.0 * ref, rtol=1e-5)
    g = np.asarray(jax.grad(lambda lg: Lr.stop_loss(jax.nn.log_softmax(lg), in_view))(args[0]))[..., 5]
    assert np.all(np.where(y == 1, g < 0, g > 0))  # descent raises Done's logit in view, lowers it out of view

    import dataclasses

    from zson_jax.config import TrainConfig
    from zson_jax.run import static_config

    assert static_config(TrainConfig(stop_loss_coef=0.1), small[0].env).stop_loss
    assert not static_config(TrainConfig(), small[0].env).stop_loss
    _, r, ep = small_update
    update = jax.jit(Lr.make_train(dataclasses.replace(small[0], stop_loss=True))[1])
    moved, _ = update(r, Lr.HParams.make(stop_loss_coef=1.0), ep)
    plain, _ = update(r, Lr.HParams.make(), ep)
    assert any(np.any(a != b) for a, b in zip(jax.tree.leaves(moved.params), jax.tree.leaves(plain.params)))


def test_attention_backward_matches_autodiff():
    """The hand-written backward of `attend` (weights recomputed) against autodiff of the plain formula."""
    def plain(q, k, v):
        return jnp.einsum("bnm,bmd->bnd", jax.nn.softmax(jnp.einsum("bnd,bmd->bnm", q, k), -1), v)

    q, k, v, w = (randn(i, (3, 7, 5)) for i in range(4))
    np.testing.assert_array_equal(attend(q, k, v), plain(q, k, v))  # the forward is the same computation
    loss = lambda f: lambda q, k, v: (f(q, k, v) * w).sum()  # noqa: E731
    got = jax.grad(loss(attend), argnums=(0, 1, 2))(q, k, v)
    want = jax.grad(loss(plain), argnums=(0, 1, 2))(q, k, v)
    for g, r in zip(got, want):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)


def test_bf16_matmul_value_and_gradients():
    """bfloat16 operands, float32 sums: value and both gradients within bfloat16 rounding of float32."""
    x = randn(0, (16, 40))
    w = randn(1, (40, 24))
    g = randn(2, (16, 24))
    y = bf16_matmul(x, w)
    assert y.dtype == jnp.float32
    xb, wb = (np.asarray(a.astype(jnp.bfloat16)).astype(np.float64) for a in (x, w))
    np.testing.assert_allclose(y, xb @ wb, rtol=1e-5, atol=1e-4)  # exact products of the rounded operands
    dx, dw = jax.grad(lambda x, w: (bf16_matmul(x, w) * g).sum(), argnums=(0, 1))(x, w)
    scale = lambda a: float(np.abs(a).max())  # noqa: E731
    ref_dx, ref_dw = np.asarray(g) @ np.asarray(w).T, np.asarray(x).T @ np.asarray(g)
    assert float(np.abs(dx - ref_dx).max()) < 2e-2 * scale(ref_dx)
    assert float(np.abs(dw - ref_dw).max()) < 2e-2 * scale(ref_dw)
    assert not np.array_equal(np.asarray(dw), ref_dw.astype(np.float32))  # bf16 rounding did take place


def test_bf16_training_update_close_to_float32(small):
    static, ep = small
    import dataclasses

    out = {}
    for dt in ("float32", "bfloat16"):
        init, update, *_ = Lr.make_train(dataclasses.replace(static, matmul_dtype=dt))
        r = init(jax.random.PRNGKey(0), Lr.HParams.make(), ep)
        _, m = jax.jit(update)(r, Lr.HParams.make(), ep)
        out[dt] = m
    # Same episodes (actions are sampled from nearly equal logits with the same key), close loss.
    assert float(out["float32"]["episodes"]) == float(out["bfloat16"]["episodes"])
    assert float(out["bfloat16"]["loss"]) == pytest.approx(float(out["float32"]["loss"]), rel=0.05, abs=1e-3)


def test_lstm_gates_are_autodiffs_bit_for_bit():
    """The hand-written backward of the gate nonlinearities (fewer per-step residuals) repeats autodiff's
    operations in its order: the same bits, eager and jitted, over a scan with a recurrent product."""
    def plain(z, c):
        i, f, g, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        return c, jax.nn.sigmoid(o) * jnp.tanh(c)

    z, c = 3 * randn(0, (6, 32)), randn(1, (6, 8))
    ct = (randn(2, (6, 8)), randn(3, (6, 8)))
    for fn in (lambda f, *a: f(*a), lambda f, *a: jax.jit(f)(*a)):
        got = fn(lambda z, c: jax.vjp(lstm_gates, z, c)[1](ct), z, c)
        want = fn(lambda z, c: jax.vjp(plain, z, c)[1](ct), z, c)
        chex.assert_trees_all_equal(got, want)
        chex.assert_trees_all_equal(fn(lstm_gates, z, c), fn(plain, z, c))

    w = 0.1 * randn(4, (8, 32))

    def loss(gates, zs, c):
        def step(carry, zt):
            c, h = gates(zt + carry[1] @ w, carry[0])
            return (c, h), h
        (c, _), hs = jax.lax.scan(step, (c, jnp.zeros_like(c)), zs)
        return (hs ** 2).sum() + c.sum()

    zs = randn(5, (5, 6, 32))
    chex.assert_trees_all_equal(jax.jit(jax.grad(lambda *a: loss(lstm_gates, *a), (0, 1)))(zs, c),
                                jax.jit(jax.grad(lambda *a: loss(plain, *a), (0, 1)))(zs, c))


def test_packed_bf16_gate_cotangent():
    """The bfloat16 LSTM's zero tap carries the gate cotangent as bfloat16 pairs in float32 words: unpacked it is
    the cotangent rounded to bfloat16, bit for bit (so the hoisted weight gradient's bits do not change), and the
    tap leaves the forward and z's own cotangent as they are."""
    g = randn(0, (3, 4, 10)) * jnp.array([1e-30, 1.0, 1e30, 0.0, -0.0] * 2)
    packed = pack_bf16(g)
    assert packed.shape == (3, 4, 5) and packed.dtype == jnp.float32
    chex.assert_trees_all_equal(unpack_bf16(packed), g.astype(jnp.bfloat16))
    z, tap = randn(1, (4, 10)), jnp.zeros((4, 5))
    chex.assert_trees_all_equal(bf16_tap(z, tap), z)
    dz, dtap = jax.grad(lambda z, t: (bf16_tap(z, t) * g[0]).sum(), (0, 1))(z, tap)
    chex.assert_trees_all_equal(dz, g[0])
    chex.assert_trees_all_equal(unpack_bf16(dtap), g[0].astype(jnp.bfloat16))


def test_hoisted_weight_gradient_equals_the_per_step_sum(bank):
    """weight_grad=hoisted forms the LSTM kernel's gradient as one product after the backward scan; autodiff
    (per_step) sums T products inside it. Two updates of SSNet (bfloat16, the default) from the same runner give
    the same metrics and parameters to float32 rounding, and the kernel moves as far in both (a hoisted
    gradient that were dropped would leave it where Adam's first steps of the other parameters put it:
    nowhere)."""
    b, _ = bank
    split = parse_split("18_4")
    ep = E.make_params(b, split)
    hp = Lr.HParams.make(lr=1e-3)
    out, r = {}, None
    for wg in Lr.WEIGHT_GRADS:
        static = Lr.StaticConfig(env=E.EnvConfig(num_rows=len(split.rows)), num_envs=4, rollout_steps=5,
                                 updates_per_call=2, matmul_dtype="bfloat16", weight_grad=wg)
        init, _, chunk, _, _ = Lr.make_train(static)
        r = jax.jit(init)(jax.random.PRNGKey(3), hp, ep) if r is None else r  # the runner does not depend on it
        r2, m = jax.jit(chunk)(r, hp, ep)
        out[wg] = (r.params, r2.params, m)
    p0, ph, mh = out["hoisted"]
    _, pp, mp = out["per_step"]
    chex.assert_trees_all_close(mh, mp, rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(ph, pp, rtol=0, atol=2e-6)
    moved = np.abs(np.asarray(ph["params"]["lstm"]["kernel"] - p0["params"]["lstm"]["kernel"])).max()
    assert moved > 1e-4, moved


def test_learning_rate_schedule(small_update):
    """lr_at: lr at the start, linear to lr x lr_final_scale at lr_decay_episodes, held after; exactly lr at
    scale 1 (every run before the schedule). In training the runner counts the episodes the metrics count, and
    once the rate has reached 0 an update leaves the parameters where they were."""
    hp = Lr.HParams.make(lr=1e-3, lr_final_scale=0.1, lr_decay_episodes=100)
    got = [float(hp.lr_at(jnp.asarray(e, jnp.int32))) for e in (0, 50, 100, 1000)]
    np.testing.assert_allclose(got, [1e-3, 5.5e-4, 1e-4, 1e-4], rtol=1e-6)
    const = Lr.HParams.make(lr=1e-3)
    for e in (0, 123_456, 10**7):
        assert np.asarray(const.lr_at(jnp.asarray(e, jnp.int32))).tobytes() == np.asarray(const.lr).tobytes()
    # the stop loss's weight likewise: linear to 0 at stop_loss_decay_episodes, 0 after, held to the bit at 0
    hp = Lr.HParams.make(stop_loss_coef=0.1, stop_loss_decay_episodes=100)
    got = [float(hp.stop_loss_at(jnp.asarray(e, jnp.int32))) for e in (0, 50, 100, 1000)]
    np.testing.assert_allclose(got, [0.1, 0.05, 0.0, 0.0], rtol=1e-6, atol=0)
    held = Lr.HParams.make(stop_loss_coef=0.1)
    for e in (0, 123_456, 10**7):
        assert np.asarray(held.stop_loss_at(jnp.asarray(e, jnp.int32))).tobytes() == \
            np.asarray(held.stop_loss_coef).tobytes()

    update, r, ep = small_update  # the runner does not depend on the hyperparameters
    hp = Lr.HParams.make(lr=1e-3, lr_final_scale=0.0, lr_decay_episodes=1)
    ended = 0
    for _ in range(8):  # 40 steps: every environment has ended an episode (30 steps at most)
        r, m = update(r, hp, ep)
        ended += int(m["episodes"])
    assert int(r.episodes) == ended >= 4
    r2, _ = update(r, hp, ep)
    chex.assert_trees_all_equal(r2.params, r.params)
    r3, _ = update(r, Lr.HParams.make(lr=1e-3), ep)  # the same state at a constant rate moves
    assert any(np.any(a != b) for a, b in zip(jax.tree.leaves(r3.params), jax.tree.leaves(r.params)))


def test_adam_eps_traced_equals_the_constant_and_smaller_moves_the_lstm_further(small_update):
    """adam_eps is traced: at its default 1e-3 the optimizer's update is the released constant's to the bit; on the
    batch means most LSTM entries have sqrt(nu) below 1e-3 (docs/training.md), so a smaller eps moves them further."""
    update, r, ep = small_update
    g = jax.tree.map(lambda x: jax.random.normal(jax.random.PRNGKey(1), x.shape) * 1e-4, r.params)
    fixed = jax.jit(lambda: Lr.optimizer(100.0).update(g, r.opt_state, r.params))()
    traced = jax.jit(lambda e: Lr.optimizer(100.0, e).update(g, r.opt_state, r.params))(jnp.float32(1e-3))
    chex.assert_trees_all_equal(traced, fixed)
    r1, _ = update(r, Lr.HParams.make(lr=1e-3), ep)
    r2, _ = update(r, Lr.HParams.make(lr=1e-3, adam_eps=1e-5), ep)
    k0 = np.asarray(r.params["params"]["lstm"]["kernel"])
    d1 = np.abs(np.asarray(r1.params["params"]["lstm"]["kernel"]) - k0)
    d2 = np.abs(np.asarray(r2.params["params"]["lstm"]["kernel"]) - k0)
    assert d2.sum() > 2 * d1.sum(), (d1.sum(), d2.sum())


def test_traced_settings_reach_the_environment_and_the_config(small):
    """Every HParams field that the environment reads is copied onto its arrays by `on`, run.hparams fills each
    field from the TrainConfig key of its name, and the sweep traces each: a setting added to one place and not
    the others fails here."""
    import dataclasses

    from zson_jax.config import TrainConfig
    from zson_jax.run import hparams
    from zson_jax.sweep import TRACED

    _, ep = small
    names = [f.name for f in dataclasses.fields(Lr.HParams)]
    assert set(TRACED) == {"seed", *names}  # the sweep vmaps exactly these in one program
    shared = [n for n in names if n in {f.name for f in dataclasses.fields(E.EnvParams)}]
    assert {"partial_reward_scale", "hide_target", "hidden_partial_reward", "failed_done_reward"} <= set(shared)
    made = {n: np.asarray(getattr(Lr.HParams.make(), n)) for n in names}
    odd = {n: (~v if v.dtype == bool else v - 0.125) for n, v in made.items()}  # each unlike its default
    on = Lr.HParams(**{n: jnp.asarray(v) for n, v in odd.items()}).on(ep)
    for n in shared:
        assert np.asarray(getattr(on, n)) == odd[n], n
    odd["lr_decay_episodes"] = np.float32(777)  # an int key in TrainConfig
    cfg = TrainConfig(**{n: (bool(v) if v.dtype == bool else v.item()) for n, v in odd.items()
                         if n != "lr_decay_episodes"}, lr_decay_episodes=777)
    hp = hparams(cfg)
    for n in names:
        assert np.asarray(getattr(hp, n)) == odd[n], n


def test_train_max_steps_is_the_training_environments_limit():
    """train_max_steps and hidden_max_steps reach the environment's static limits (the env's truncation at
    max_steps: test_env; the hidden episodes' draw: test_properties), and the evaluation episodes keep their own
    100 / 200."""
    from zson_jax.config import TrainConfig
    from zson_jax.run import Experiment

    ex = Experiment(TrainConfig(split="18_4", num_envs=4, rollout_steps=5, train_max_steps=12, hidden_max_steps=40))
    assert ex.env_cfg.max_steps == 12 and ex.static.env.max_steps == 12 and ex.static.env.hidden_max_steps == 40
    assert set(np.unique(np.asarray(ex.episodes(per_room=2)["max_steps"]))) == {100, 200}
    assert Experiment(TrainConfig(split="18_4", num_envs=4, rollout_steps=5)).env_cfg.max_steps == 30
