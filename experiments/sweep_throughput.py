"""A 3-seed sweep (one vmapped program) against the same three runs one after another: total training env
steps/s at 16, 64 and 256 environments per member, and how far a vmapped member drifts from its run alone.
`python experiments/sweep_throughput.py [num_envs ...]`, one JSON line per size (docs/performance.md)."""

from __future__ import annotations

import json
import sys

import jax
import numpy as np

from zson_jax.timing import best_time
from zson_jax.config import TrainConfig
from zson_jax.loop import compile_program

SEEDS = (0, 1, 2)
UPDATES = 10  # updates per timed call
REPEATS = 3


def main(sizes):
    for n in sizes:
        cfgs = [TrainConfig(split="18_4", num_envs=n, updates_per_call=UPDATES, seed=s, lr=1e-3) for s in SEEDS]
        vm = compile_program(cfgs, vmapped=True)
        ones = [compile_program([c], vmapped=False, ex=vm.ex) for c in cfgs]
        ep = vm.ex.env_params
        r3 = vm.init(vm.keys, vm.hp, ep)
        r1 = [p.init(p.keys, p.hp, ep) for p in ones]
        steps = n * cfgs[0].rollout_steps * UPDATES
        t3 = best_time(vm.chunk, r3, vm.hp, ep, repeats=REPEATS)
        t1 = sum(best_time(p.chunk, r, p.hp, ep, repeats=REPEATS) for p, r in zip(ones, r1))
        # drift after 100 updates from the same start: parameters and the summed metrics of the last call
        for _ in range(100 // UPDATES):
            r3, m3 = vm.chunk(r3, vm.hp, ep)
            out = [p.chunk(r, p.hp, ep) for p, r in zip(ones, r1)]
            r1 = [o[0] for o in out]
        rel = max(float(np.max(np.abs(np.asarray(a)[i] - np.asarray(b))) / (np.max(np.abs(np.asarray(b))) + 1e-30))
                  for i, r in enumerate(r1)
                  for a, b in zip(jax.tree.leaves(r3.params), jax.tree.leaves(r.params)))
        same_eps = all(int(m3["episodes"][i]) == int(out[i][1]["episodes"]) for i in range(len(SEEDS)))
        print(json.dumps({"num_envs": n, "members": len(SEEDS), "sweep_sps": round(len(SEEDS) * steps / t3),
                          "sequential_sps": round(len(SEEDS) * steps / t1), "speedup": round(t1 / t3, 2),
                          "param_rel_diff_after_100_updates": float(f"{rel:.3g}"),
                          "same_episode_counts_after_100_updates": same_eps}), flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [16, 64, 256])
