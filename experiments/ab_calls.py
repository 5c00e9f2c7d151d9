"""A/B of training calls in one process: `python experiments/ab_calls.py [key=value ...] "k=a|k=b" ...` builds each
combination of the |-separated variants (over the common keys, at the final runs' 16 x 5 with no hidden or vocabulary
episodes), alternates 20-update calls of them 8 times and prints each one's median and fastest call (docs/performance.md)."""
import sys, time, json
import jax, numpy as np
from zson_jax.config import TrainConfig, parse_overrides
from zson_jax.run import Experiment
common = [a for a in sys.argv[1:] if "|" not in a]
variants = [a.split("|") for a in sys.argv[1:] if "|" in a] or [[""]]
import itertools
combos = list(itertools.product(*variants))
progs = []
for combo in combos:
    argv = ["hide_target=0", "vocab_targets=0", "updates_per_call=20"] + common + [c for c in combo if c]
    ex = Experiment(parse_overrides(TrainConfig, argv))
    r = jax.jit(ex.init)(jax.random.PRNGKey(0), ex.hp, ex.env_params)
    c = jax.jit(ex.chunk).lower(r, ex.hp, ex.env_params).compile()
    r, _ = c(r, ex.hp, ex.env_params); jax.block_until_ready(r)
    progs.append([combo, ex, c, r, []])
for _ in range(8):
    for p in progs:
        combo, ex, c, r, ts = p
        t = time.perf_counter(); r, _ = c(r, ex.hp, ex.env_params); jax.block_until_ready(r); ts.append(time.perf_counter() - t); p[3] = r
for combo, ex, c, r, ts in progs:
    print(json.dumps({"variant": " ".join(combo), "median_s": round(float(np.median(ts)), 4), "min_s": round(min(ts), 4)}))
