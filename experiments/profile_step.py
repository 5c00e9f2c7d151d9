"""Where the time of a training update (or of the environment loop) goes: `python experiments/profile_step.py
[train|env] [model=ssnet] [num_envs=256] [rollout_steps=20] [matmul_dtype=bfloat16] [attention=kernel]
[weight_grad=hoisted] [members=1] [lstm_product=xla] [repeat=3] [top=25]` traces one compiled call with jax.profiler and
prints the XLA operations that took longest, summed over the call, with the model or env code they come
from (the op_name of the optimized HLO). Figures quoted in docs/performance.md."""

from __future__ import annotations

import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from zson_jax import env as E
from zson_jax import learning as Lr
from zson_jax.bench import make_env_loop
from zson_jax.config import TrainConfig, neutral_where_unused
from zson_jax.loop import member_hparams
from zson_jax.run import Experiment
from zson_jax.scenes import load_bank
from zson_jax.vocab import parse_split


def compiled_call(what: str, num_envs: int, matmul_dtype: str, rollout_steps: int = 20, attention: str = "kernel",
                  weight_grad: str = "hoisted", members: int = 1, model: str = "ssnet",
                  lstm_product: str = "xla"):
    if what == "train" and model != "ssnet":  # a baseline's tables (view grids, graph) as the bench builds them
        if members > 1:
            raise SystemExit("error: members= is for SSNet's sweep program only")
        tc = TrainConfig(model=model, num_envs=num_envs, rollout_steps=rollout_steps, updates_per_call=5,
                         matmul_dtype=matmul_dtype, weight_grad=weight_grad, lstm_product=lstm_product)
        neutral_where_unused(tc, set())
        ex = Experiment(tc)
        args = (jax.jit(ex.init)(jax.random.PRNGKey(0), ex.hp, ex.env_params), ex.hp, ex.env_params)
        return jax.jit(ex.chunk).lower(*args).compile(), args, num_envs * rollout_steps * 5
    split = parse_split("14_8")
    bank, _ = load_bank()
    ep = E.make_params(bank, split)
    ecfg = E.EnvConfig(num_rows=len(split.rows))
    if what == "train":
        static = Lr.StaticConfig(env=ecfg, num_envs=num_envs, rollout_steps=rollout_steps, updates_per_call=5,
                                 matmul_dtype=matmul_dtype, attention=attention, weight_grad=weight_grad)
        init, _, chunk, _, _ = Lr.make_train(static)
        hp = Lr.HParams.make()
        if members > 1:  # as loop.compile_program builds a sweep's program
            keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(members))
            hp, axes = member_hparams([hp] * members)  # shared settings unbatched, as the sweep passes them
            init, chunk = jax.vmap(init, in_axes=(0, axes, None)), jax.vmap(chunk, in_axes=(0, axes, None))
            args = (jax.jit(init)(keys, hp, ep), hp, ep)
        else:
            args = (jax.jit(init)(jax.random.PRNGKey(0), hp, ep), hp, ep)
        return jax.jit(chunk).lower(*args).compile(), args, members * num_envs * rollout_steps * 5

    env_loop = make_env_loop(ecfg, num_envs, 200)  # what zson_jax.bench measures as env_sps
    args = (jax.random.PRNGKey(0), ep)
    return jax.jit(env_loop).lower(*args).compile(), args, num_envs * 200


def main(argv):
    what = argv[0] if argv and "=" not in argv[0] else "train"
    kv = dict(a.split("=", 1) for a in argv if "=" in a)
    n, dtype, top = int(kv.get("num_envs", 256)), kv.get("matmul_dtype", "bfloat16"), int(kv.get("top", 25))
    compiled, args, steps = compiled_call(what, n, dtype, int(kv.get("rollout_steps", 20)), kv.get("attention", "kernel"),
                                          kv.get("weight_grad", "hoisted"), int(kv.get("members", 1)),
                                          kv.get("model", "ssnet"), kv.get("lstm_product", "xla"))
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(int(kv.get("repeat", 3))):  # unprofiled, for the call's own time
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(f"{what}: {best * 1e3:.0f} ms per call (best of {len(times)}), {steps / best:,.0f} env steps/s")
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        with gzip.open(next(Path(d).rglob("*.trace.json.gz"))) as f:
            trace = json.load(f)
    ops = collections.Counter()
    for e in trace["traceEvents"]:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor", "SlinkyThreadPool")):
            ops[e["name"]] += e.get("dur", 0)
    hlo = {}
    for line in compiled.as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+)", line)
        if m:
            src = re.search(r'op_name="([^"]*)"', line)
            hlo.setdefault(m.group(1), (m.group(2), src.group(1) if src else ""))
    total = sum(ops.values())
    print(f"{what}: num_envs={n} matmul_dtype={dtype}: {total / 1e3:.0f} ms of XLA operations for {steps} env "
          f"steps (under the profiler)")
    for name, us in ops.most_common(top):
        shape, src = hlo.get(name, ("", ""))
        src = re.sub(r"jit\(\w+\)/|while/body/|closed_call/|jvp\(\)/|vmap\(\)/", "", src)
        print(f"{100 * us / total:5.1f}%  {us / 1e3:8.1f} ms  {name[:30]:30s} {shape[:32]:32s} {src[-60:]}")


if __name__ == "__main__":
    main(sys.argv[1:])
