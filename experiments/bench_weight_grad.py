"""weight_grad=hoisted against per_step, timed in one process: `python experiments/bench_weight_grad.py
[16x5x40:xla ...]` (each argument num_envs x rollout_steps x updates per call : attention), one compiled chunk
per path, called alternately, median of 5 calls each. Figures quoted in docs/performance.md."""

from __future__ import annotations

import sys
import time

import jax
import numpy as np

from zson_jax import env as E
from zson_jax import learning as Lr
from zson_jax.scenes import load_bank
from zson_jax.vocab import parse_split

DEFAULT = ["16x5x40:xla", "48x5x20:xla", "256x20x3:kernel", "1024x20x1:kernel"]


def main(argv):
    split = parse_split("14_8")
    bank, _ = load_bank()
    ep = E.make_params(bank, split)
    ecfg = E.EnvConfig(num_rows=len(split.rows))
    for arg in argv or DEFAULT:
        shape, att = arg.split(":")
        n, t, u = shape.split("x")
        n, t, u = int(n), int(t), int(u)
        calls = {}
        for wg in Lr.WEIGHT_GRADS:
            static = Lr.StaticConfig(env=ecfg, num_envs=n, rollout_steps=t, updates_per_call=u,
                                     matmul_dtype="bfloat16", weight_grad=wg, attention=att)
            init, _, chunk, _, _ = Lr.make_train(static)
            hp = Lr.HParams.make()
            r = jax.jit(init)(jax.random.PRNGKey(0), hp, ep)
            f = jax.jit(chunk).lower(r, hp, ep).compile()
            jax.block_until_ready(f(r, hp, ep))  # warm-up
            calls[wg] = (f, r, hp)
        times = {k: [] for k in calls}
        for _ in range(5):
            for k, (f, r, hp) in calls.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(r, hp, ep))
                times[k].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in times.items()}
        sps = ", ".join(f"{k} {n * t * u / v:,.0f} train steps/s" for k, v in med.items())
        print(f"num_envs={n} rollout_steps={t} attention={att}: {sps}; hoisted/per_step "
              f"{med['per_step'] / med['hoisted']:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
