"""The CPU observation kernel: built here, bit for bit the XLA path (every pose of the real bank, under
vmap, in env.step and through training), and a clear fallback or error where it cannot be built."""

import os
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zson_jax import env as E
from zson_jax import kernels
from zson_jax import learning as Lr
from zson_jax.scenes import NUM_ACTIONS
from zson_jax.vocab import parse_split


@pytest.fixture(scope="module")
def params(bank):
    return {s: E.make_params(bank[0], parse_split(s)) for s in ("14_8", "18_4")}


def test_kernel_builds_here():
    assert kernels.unavailable_reason() is None
    assert E.use_kernel(E.EnvConfig(num_rows=93)) and not E.use_kernel(E.EnvConfig(num_rows=93, observe="xla"))


def both(ep):
    """The two paths, jitted with the tables as an argument (not closed over: XLA would fold them in)."""
    def call(kernel):
        return jax.jit(jax.vmap(lambda e, p, t: E.observe(e, p, t, kernel), in_axes=(None, 0, 0)))

    fx, fk = call(False), call(True)
    return (lambda p, t: fx(ep, p, t)), (lambda p, t: fk(ep, p, t))


def test_kernel_equals_xla_on_every_pose(params):
    ep = params["14_8"]
    fx, fk = both(ep)
    P = ep.row_slot.shape[0]
    rng = np.random.default_rng(0)
    for lo in range(0, P, 1 << 16):
        pose = jnp.arange(lo, min(P, lo + (1 << 16)), dtype=jnp.int32)
        target = jnp.asarray(rng.integers(0, 22, pose.shape[0]), jnp.int32)
        a, b = fx(pose, target), fk(pose, target)
        chex.assert_shape(b, (pose.shape[0], 93, 5))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # out-of-range indices behave as jnp indexing does (wrap negatives, clamp)
    odd_pose = jnp.array([-1, -P, -P - 5, P, P + 7, 0], jnp.int32)
    odd_target = jnp.array([-1, 22, 40, -30, 0, 5], jnp.int32)
    np.testing.assert_array_equal(np.asarray(fx(odd_pose, odd_target)), np.asarray(fk(odd_pose, odd_target)))


def test_kernel_under_nested_vmap_and_other_split(params):
    ep = params["18_4"]  # 97 rows
    rng = np.random.default_rng(1)
    pose = jnp.asarray(rng.integers(0, ep.row_slot.shape[0], (3, 40)), jnp.int32)
    target = jnp.asarray(rng.integers(0, 22, (3, 40)), jnp.int32)
    def nested(k):
        inner = jax.vmap(lambda e, p, t: E.observe(e, p, t, k), in_axes=(None, 0, 0))
        return jax.jit(jax.vmap(inner, in_axes=(None, 0, 0)))

    a, b = nested(False)(ep, pose, target), nested(True)(ep, pose, target)
    chex.assert_shape(b, (3, 40, 97, 5))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(b[..., 0].sum()) > 0  # some detections are visible, so rows were written


def test_step_is_the_same_with_either_path(params):
    ep = params["14_8"]
    N = 64

    def rollout(observe):
        cfg = E.EnvConfig(num_rows=93, max_steps=10, observe=observe)

        def run(ep, key):
            state, obs = jax.vmap(E.reset, in_axes=(None, None, 0))(cfg, ep, jax.random.split(key, N))

            def body(state, k):
                ka, kw = jax.random.split(k)
                action = jax.random.randint(ka, (N,), 0, NUM_ACTIONS)
                state, obs, reward, done, info = jax.vmap(E.step, in_axes=(None, None, 0, 0, 0, None))(
                    cfg, ep, state, action, E.reset_words(kw, N), True)
                return state, (obs, reward, done, info["terminal_obs"])

            return obs, jax.lax.scan(body, state, jax.random.split(key, 40))[1]

        return jax.jit(run)(ep, jax.random.PRNGKey(4))

    a, b = rollout("xla"), rollout("kernel")
    assert int(a[1][2].sum()) > 0  # episodes ended and were reset within the 40 steps
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.heavy(25)
def test_training_is_bit_identical_with_either_observation_path_and_follows_xla_with_the_attention_kernel(params):
    """Two updates from the same key at test_cli.TINY's sizes (its program, the observation kernel with XLA's
    attention, is one the command-line tests compile too), three programs: the observation kernel against XLA's
    observation (both with XLA's attention) bit for bit; then the attention kernel against XLA's attention (both
    with the observation kernel), whose parameters differ by float32 rounding only, its backward the weights-only
    one (the observations take no gradient)."""
    ep = params["18_4"]
    assert E.use_kernel(E.EnvConfig(num_rows=97))  # auto (the command line's setting, hence its program) is the kernel
    out = {}
    for observe, attention in (("xla", "xla"), ("kernel", "xla"), ("kernel", "kernel")):
        static = Lr.StaticConfig(env=E.EnvConfig(num_rows=97, observe="auto" if observe == "kernel" else observe),
                                 num_envs=4, rollout_steps=5, updates_per_call=2, matmul_dtype="bfloat16",
                                 attention=attention)
        init, _, chunk, _, _ = Lr.make_train(static)
        hp = Lr.HParams.make(lr=1e-3)
        runner0 = jax.jit(init)(jax.random.PRNGKey(0), hp, ep)
        if attention == "kernel":  # the observations take no gradient: the weights-only backward
            hlo = jax.jit(chunk).lower(runner0, hp, ep).as_text()
            assert "zson_attend_backward_weights" in hlo and "zson_attend_backward(" not in hlo
        runner, metrics = jax.jit(chunk)(runner0, hp, ep)
        out[observe, attention] = (runner.params, runner.obs, metrics)
    for x, y in zip(jax.tree.leaves(out["xla", "xla"]), jax.tree.leaves(out["kernel", "xla"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    (p_x, _, m_x), (p_k, _, m_k) = out["kernel", "xla"], out["kernel", "kernel"]
    chex.assert_trees_all_close(p_k, p_x, rtol=1e-4, atol=1e-6)
    chex.assert_trees_all_close(m_k["loss"], m_x["loss"], rtol=1e-4)
    assert any(np.any(np.asarray(a) != np.asarray(b)) for a, b in zip(jax.tree.leaves(p_k), jax.tree.leaves(p_x)))


FALLBACK = textwrap.dedent("""
    from zson_jax import env as E
    from zson_jax.errors import UserError
    print("auto uses kernel:", E.use_kernel(E.EnvConfig(num_rows=93)))
    try:
        E.use_kernel(E.EnvConfig(num_rows=93, observe="kernel"))
    except UserError as e:
        print("error:", e)
""")


def test_without_a_compiler_auto_falls_back_and_kernel_is_an_error(tmp_path):
    env = dict(os.environ, CXX=str(tmp_path / "no-such-c++"), ZSON_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, "-c", FALLBACK], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "auto uses kernel: False" in r.stdout
    assert "error: observe=kernel: the observation kernel is unavailable (no C++ compiler" in r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "using the XLA path" in lines[0], r.stderr


def test_build_is_cached_by_source(tmp_path, monkeypatch):
    import ctypes
    import shutil

    # A compiler wrapper that logs each call: the test counts real builds, not the names they would have.
    log = tmp_path / "calls"
    cxx = tmp_path / "cxx"
    cxx.write_text(f'#!/bin/sh\necho x >> {log}\nexec {shutil.which("c++")} "$@"\n')
    cxx.chmod(0o755)
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("ZSON_CACHE", str(tmp_path / "cache"))
    builds = lambda: len(log.read_text().splitlines()) if log.exists() else 0  # noqa: E731
    src = tmp_path / "k.cc"
    src.write_text('extern "C" int zson_probe() { return 1; }\n')
    [lib] = kernels._build_many([(src, ())])
    assert builds() == 1 and ctypes.CDLL(str(lib)).zson_probe() == 1
    assert kernels._build_many([(src, ())]) == [lib] and builds() == 1  # the second call finds it and compiles nothing
    src.write_text('extern "C" int zson_probe() { return 2; }\n')
    [lib2] = kernels._build_many([(src, ())])
    assert builds() == 2 and lib2 != lib and ctypes.CDLL(str(lib2)).zson_probe() == 2  # an edit rebuilds
    # several sources in one call, compiled side by side: a failed one is its own error, the others built
    bad = tmp_path / "bad.cc"
    bad.write_text("not C++\n")
    src.write_text('extern "C" int zson_probe() { return 3; }\n')
    lib3, err = kernels._build_many([(src, ()), (bad, ())])
    assert builds() == 4 and ctypes.CDLL(str(lib3)).zson_probe() == 3
    assert isinstance(err, RuntimeError) and "failed on bad.cc" in str(err)
    assert sorted(p.suffix for p in (tmp_path / "cache").iterdir()) == [".lock", ".so", ".so", ".so"]  # no tmp left
    # a "compiler" that cannot be started: the error, and still no temporary file left
    junk = tmp_path / "junk-c++"
    junk.write_bytes(b"\x7fELF\x00")
    junk.chmod(0o755)
    monkeypatch.setenv("CXX", str(junk))
    with pytest.raises(OSError):
        kernels._build_many([(bad, ())])
    assert sorted(p.suffix for p in (tmp_path / "cache").iterdir()) == [".lock", ".so", ".so", ".so"]


def test_kernel_with_one_side_unbatched_and_refusing_batched_tables(params):
    ep = params["14_8"]
    pose = jnp.arange(1000, 1100, dtype=jnp.int32)
    for in_axes, args in [((None, 0, None), (pose, jnp.int32(3))), ((None, None, 0), (jnp.int32(7), pose % 22))]:
        a, b = (jax.jit(jax.vmap(lambda e, p, t: E.observe(e, p, t, k), in_axes=in_axes))(ep, *args)
                for k in (False, True))
        chex.assert_shape(b, (100, 93, 5))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    stacked = jax.tree.map(lambda x: jnp.stack([x, x]), ep)  # a vmap over the tables themselves
    with pytest.raises(Exception, match="use observe=xla"):
        jax.jit(jax.vmap(lambda e: E.observe(e, jnp.int32(5), jnp.int32(2), True)))(stacked).block_until_ready()


# --- the self-attention kernel (csrc/attend.cc) -----------------------------------------------------------

def _attention_inputs(params, num_poses, B=64, seed=0):
    """The real observations of B random poses, SSNet's untrained Q, K and V kernels stacked (3, 5, 5) and a
    random output cotangent."""
    from zson_jax.models.ssnet import SSNet
    from zson_jax.models.layers import lstm_carry

    ep = params["14_8"]
    rng = np.random.default_rng(seed)
    pose = jnp.asarray(rng.integers(0, num_poses, B), jnp.int32)
    target = jnp.asarray(rng.integers(0, 22, B), jnp.int32)
    obs = jax.vmap(lambda p, t: E.observe(ep, p, t))(pose, target)
    model = SSNet()
    variables = model.init(jax.random.PRNGKey(seed), lstm_carry(B), obs, jnp.zeros((B, NUM_ACTIONS)))
    w = jnp.stack([variables["params"][name]["kernel"] * 3.0 for name in ("query", "key", "value")])  # sharper
    return obs, w, jnp.asarray(rng.normal(size=obs.shape).astype(np.float32))


def _projected(x, w):  # the XLA formulation, as SSNet's attention=xla path computes it
    from zson_jax.models.layers import attend

    return attend(x @ w[0], x @ w[1], x @ w[2])


def test_attention_kernel_matches_xla_forward_and_backward(params, bank):
    from zson_jax.models.layers import attend_kernel

    assert kernels.attend_unavailable_reason() is None
    rng = np.random.default_rng(1)
    rand = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))  # noqa: E731
    # SSNet's size, then a last block of 4 rows with d = 3, and fewer rows than one block
    cases = [_attention_inputs(params, bank[0].next_pose.shape[0])] + [
        (rand(b, n, d), rand(3, d, d), rand(b, n, d)) for b, n, d in ((32, 93, 5), (4, 20, 3), (2, 7, 8))]
    for x, w, g in cases:
        outs = []
        for f in (_projected, attend_kernel):
            y, vjp = jax.vjp(jax.jit(f), x, w)
            outs.append((y, *vjp(g)))
        # float32 rounding (other summation orders, exp as a polynomial of about 1 ulp), which the real
        # observations' sharp weights amplify to a few 1e-5 of the largest gradient
        for a, b in zip(outs[1], outs[0]):
            chex.assert_trees_all_close(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))
    # the kernel is built for widths 5 and 8: d = 3 above ran padded to 8 (zeros in front), 5 and 8 as they are
    assert [kernels._pad_width(jnp.zeros((1, d))) for d in (1, 3, 5, 7, 8)] == [7, 5, 0, 1, 0]
    with pytest.raises(ValueError, match="feature size 9 outside 1..8"):
        attend_kernel(jnp.ones((2, 3, 9)), jnp.ones((3, 9, 9)))


def test_attention_kernel_weights_only_backward_matches_xla(params, bank):
    """Where the input takes no gradient (SSNet's observations), the backward forms dw alone and runs the keys out
    of view (inputs 0 but the last) as scalars per row: dw as XLA's to float32 rounding, on the real observations
    and on inputs with every mix of such keys (none, some, all; a last block of 4 rows with d = 3)."""
    from zson_jax.models.layers import attend_kernel

    rng = np.random.default_rng(2)

    def sparse(b, n, d, shares):  # each environment its share of keys out of view (only the last column set)
        x = rng.normal(size=(b, n, d)).astype(np.float32)
        x[rng.random((b, n)) < np.resize(shares, b)[:, None], :-1] = 0.0
        return jnp.asarray(x)

    rand = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))  # noqa: E731
    cases = [_attention_inputs(params, bank[0].next_pose.shape[0])] + [
        (sparse(b, n, d, shares), rand(3, d, d), rand(b, n, d))
        for b, n, d, shares in ((12, 93, 5, [0.0, 0.9, 1.0]), (4, 20, 3, [0.7]), (2, 7, 8, [0.5]))]
    for x, w, g in cases:
        grads = [jax.jit(jax.grad(lambda w, f=f: jnp.sum(f(x, w) * g)))(w) for f in (_projected, attend_kernel)]
        chex.assert_trees_all_close(grads[1], grads[0], rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(grads[0]))))
        # the general backward (x takes a gradient too) gives the same dw to rounding
        _, vjp = jax.vjp(attend_kernel, x, w)
        chex.assert_trees_all_close(grads[1], vjp(g)[1], rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(grads[0]))))
    x, w, g = cases[0]
    hlo = jax.jit(jax.grad(lambda w: jnp.sum(attend_kernel(x, w) * g))).lower(w).as_text()
    assert "zson_attend_backward_weights" in hlo
    both = jax.jit(jax.grad(lambda x, w: jnp.sum(attend_kernel(x, w) * g), argnums=(0, 1))).lower(x, w).as_text()
    assert "zson_attend_backward_weights" not in both and "zson_attend_backward(" in both


def test_attention_kernel_under_vmap_and_with_nan(params, bank):
    """A sweep's members (each its own weights) equal their runs alone bit for bit, in the output and in both
    gradients; unbatched weights serve every member; a NaN reaches its environment's output only."""
    from zson_jax.models.layers import attend_kernel

    x, w, g = _attention_inputs(params, bank[0].next_pose.shape[0], B=24)
    xs, ws, gs = x.reshape(3, 8, 93, 5), jnp.stack([w, w * 0.5, -w]), g.reshape(3, 8, 93, 5)
    def value_and_grads(x, w, g):
        y, vjp = jax.vjp(attend_kernel, x, w)
        return (y, *vjp(g))
    members = jax.jit(jax.vmap(value_and_grads))(xs, ws, gs)
    for i in range(3):
        alone = jax.jit(value_and_grads)(xs[i], ws[i], gs[i])
        for a, b in zip(members, alone):
            np.testing.assert_array_equal(np.asarray(a[i]), np.asarray(b))
    shared = jax.vmap(attend_kernel, in_axes=(0, None))(xs, w)  # one weight set for every member
    np.testing.assert_array_equal(np.asarray(shared).reshape(x.shape), np.asarray(jax.jit(attend_kernel)(x, w)))
    y = jax.jit(attend_kernel)(x.at[5, 7, 2].set(jnp.nan), w)
    bad = np.isnan(np.asarray(y)).any(axis=(1, 2))
    assert bad[5] and bad.sum() == 1


def test_ssnet_takes_the_same_parameters_on_either_attention_path():
    from zson_jax.models.layers import lstm_carry
    from zson_jax.models.ssnet import SSNet

    B = 4
    args = (lstm_carry(B), jnp.ones((B, 93, 5)), jnp.zeros((B, NUM_ACTIONS)))
    a, b = (SSNet(attention=att).init(jax.random.PRNGKey(3), *args) for att in ("xla", "kernel"))
    chex.assert_trees_all_equal(a, b)


def test_attention_auto_takes_the_kernel_from_attention_kernel_from():
    """auto: the kernel from attention_kernel_from environments (16), XLA below and for other models; a run
    recorded before the key (config.json without it) keeps its threshold of 64, so its 16 environments stay on
    XLA and its numbers reproduce."""
    import dataclasses

    from zson_jax.config import TrainConfig, from_saved
    from zson_jax.run import attention_impl

    assert attention_impl(TrainConfig(num_envs=16)) == "kernel"
    assert attention_impl(TrainConfig(num_envs=8)) == "xla"
    assert attention_impl(TrainConfig(num_envs=16, model="mjolnir")) == "xla"
    assert attention_impl(TrainConfig(num_envs=16, attention_kernel_from=32)) == "xla"
    saved = {k: v for k, v in dataclasses.asdict(TrainConfig(num_envs=16)).items() if k != "attention_kernel_from"}
    assert attention_impl(TrainConfig(**from_saved(saved))) == "xla"
    assert attention_impl(TrainConfig(**from_saved({**saved, "num_envs": 64}))) == "kernel"


def test_packed_product_equals_the_bfloat16_product_and_keeps_its_backward():
    """The packed product (csrc/product.cc) against XLA's bfloat16 product (bf16_matmul): its pack rounds as XLA's
    convert does (the bfloat16 copy bit for bit), its forward sums the same bfloat16 operands to float32 rounding, at an
    odd K and a row count that is no multiple of the kernel's 8-row blocks; its backward is bf16_matmul's, bit for bit."""
    from conftest import randn

    from zson_jax.models.layers import bf16_matmul, packed_matmul

    assert kernels.product_unavailable_reason() is None
    x, w, g = randn(0, (13, 199)), randn(1, (199, 64)), randn(2, (13, 64))
    packed, plain = jax.jit(kernels.pack_bf16)(w)
    chex.assert_shape(packed, (2, 100, 32, 2))
    np.testing.assert_array_equal(np.asarray(plain).view(np.uint16), np.asarray(w.astype(jnp.bfloat16)).view(np.uint16))
    got, want = jax.jit(packed_matmul)(x, w, (packed, plain)), jax.jit(bf16_matmul)(x, w)
    exact = np.asarray(x.astype(jnp.bfloat16), np.float64) @ np.asarray(w.astype(jnp.bfloat16), np.float64)
    np.testing.assert_allclose(got, exact, rtol=0, atol=2e-5 * np.abs(exact).max())
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * np.abs(exact).max())
    loss = lambda f: lambda x, w, *p: (f(x, w, *p) * g).sum()  # noqa: E731
    gx, gw = jax.jit(jax.grad(loss(packed_matmul), (0, 1)))(x, w, (packed, plain))
    rx, rw = jax.jit(jax.grad(loss(bf16_matmul), (0, 1)))(x, w)
    chex.assert_trees_all_equal((gx, gw), (rx, rw))


def test_packed_product_rows_and_vmapped_members_are_independent():
    """Each row's sums, and each vmapped member's, do not depend on the others (the same bits alone and together)."""
    from conftest import randn

    xs, ws = randn(3, (3, 16, 983)), randn(4, (3, 983, 2048))
    ps = jax.jit(jax.vmap(kernels.pack_bf16))(ws)[0]
    ys = jax.jit(jax.vmap(kernels.packed_product))(xs, ps)
    alone = jax.jit(kernels.packed_product)(xs[1], kernels.pack_bf16(ws[1])[0])
    np.testing.assert_array_equal(ys[1], alone)
    np.testing.assert_array_equal(jax.jit(kernels.packed_product)(xs[1, 5:7], ps[1]), alone[5:7])


def test_lstm_product_auto_and_the_records_before_it():
    """auto: the kernel for a bfloat16 product on a CPU with AVX512-BF16 and no AMX, else XLA; float32 and a run
    recorded before the key (config.json without it) keep XLA's product."""
    import dataclasses

    from zson_jax.config import TrainConfig, from_saved
    from zson_jax.run import lstm_product_impl
    from zson_jax.timing import cpu_flags

    flags = set(cpu_flags().split())
    here = "kernel" if "avx512_bf16" in flags and "amx_bf16" not in flags else "xla"
    assert lstm_product_impl(TrainConfig(matmul_dtype="bfloat16")) == here
    assert lstm_product_impl(TrainConfig(matmul_dtype="bfloat16", model="zs_baseline")) == here
    assert lstm_product_impl(TrainConfig(matmul_dtype="float32")) == "xla"
    assert lstm_product_impl(TrainConfig(matmul_dtype="bfloat16", lstm_product="kernel")) == "kernel"
    saved = {k: v for k, v in dataclasses.asdict(TrainConfig(matmul_dtype="bfloat16")).items() if k != "lstm_product"}
    assert lstm_product_impl(TrainConfig(**from_saved(saved))) == "xla"


def test_a_resume_keeps_its_lstm_product(tmp_path):
    """lstm_product=auto (the command line's default) on a resume takes the run's own, XLA's for a run recorded
    before the key, so that such a run resumes (check_out_dir compares the key) and keeps its bits."""
    import dataclasses
    import json

    from zson_jax.config import TrainConfig, parse_overrides
    from zson_jax.run import check_out_dir

    out = tmp_path / "old"
    out.mkdir()
    old = {k: v for k, v in dataclasses.asdict(TrainConfig(matmul_dtype="bfloat16", out_dir=str(out))).items()
           if k != "lstm_product"}
    (out / "config.json").write_text(json.dumps(old))
    cfg = parse_overrides(TrainConfig, ["matmul_dtype=bfloat16", f"out_dir={out}", "resume=true"])
    assert cfg.lstm_product == "xla" and check_out_dir(cfg)["lstm_product"] == "xla"
    (out / "config.json").write_text(json.dumps({**old, "lstm_product": "kernel"}))
    assert parse_overrides(TrainConfig, ["matmul_dtype=bfloat16", f"out_dir={out}", "resume=true"]).lstm_product == \
        "kernel"


def test_training_with_the_packed_product_follows_xla_and_takes_it_in_the_update():
    """Two updates of SSNet from the same key on either product (test_cli.TINY's sizes, self-attention off: the
    cheapest program to compile that holds an LSTM): the compiled update calls the pack and the product kernel, and
    the parameters agree to the rounding of another summation order (ZS-Baseline's 3,648-wide product, whose sums
    XLA splits, is test_packed_product_equals_the_bfloat16_product_and_keeps_its_backward's case)."""
    from zson_jax.config import TrainConfig, parse_overrides
    from zson_jax.run import Experiment

    out = {}
    for lp in ("xla", "kernel"):
        ex = Experiment(parse_overrides(TrainConfig, ["split=18_4", "self_attention=false", "num_envs=4",
                                                      "rollout_steps=5", "updates_per_call=2", "matmul_dtype=bfloat16",
                                                      f"lstm_product={lp}"]))
        r0 = jax.jit(ex.init)(jax.random.PRNGKey(0), ex.hp, ex.env_params)
        hlo = jax.jit(ex.chunk).lower(r0, ex.hp, ex.env_params).as_text()
        assert (kernels.PACKED_PRODUCT in hlo, kernels.PACK_BF16 in hlo) == ((lp == "kernel"),) * 2
        out[lp] = jax.jit(ex.chunk)(r0, ex.hp, ex.env_params)
    (p_x, m_x), (p_k, m_k) = (out[k] for k in ("xla", "kernel"))
    chex.assert_trees_all_close(p_k.params, p_x.params, rtol=1e-3, atol=1e-5)
    chex.assert_trees_all_close(m_k["loss"], m_x["loss"], rtol=1e-3)
