#!/usr/bin/env bash
# One prepared GPU window (the device tool's 15 minutes): `bash experiments/gpu_check.sh [OUT]` on a machine with an
# NVIDIA GPU and jax's CUDA wheels (`pip install -e ".[cuda]"`, or wheels carried in). Writes OUT (default $OUT or
# runs/gpu_check) /bench.jsonl: `python -m zson_jax.bench` for each model at 256 to 16,384 environments (rollout 5,
# the recipe's; a size that runs out of memory or time is logged and skipped); /sweep.jsonl: a 12-member vmapped
# SSNet program's env steps/s (experiments/sweep_throughput.py's method, 12 seeds); /tests.log: the suite's tests
# whose code differs on a GPU (the XLA observation and attention paths, sharding, sweeps, learning). Each part has a
# time limit, so that the whole fits the window; docs/performance.md takes its figures.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-runs/gpu_check}}
mkdir -p "$out"
PY=${PY:-python3}
$PY -c 'import jax; print(jax.devices())' | tee "$out/devices.txt"
for model in ssnet zs_baseline mjolnir; do
  for n in 256 1024 4096 16384; do
    timeout 120 $PY -m zson_jax.bench model=$model num_envs=$n rollout_steps=5 updates_per_call=10 \
      eval_episodes_per_room=25 >>"$out/bench.jsonl" 2>>"$out/bench.err" || echo "{\"model\": \"$model\", \"num_envs\": $n, \"failed\": true}" >>"$out/bench.jsonl"
  done
done
timeout 180 $PY - <<'PYEOF' >>"$out/sweep.jsonl" 2>>"$out/sweep.err"
import json
from zson_jax.config import TrainConfig
from zson_jax.loop import compile_program
from zson_jax.timing import best_time
for n in (256, 1024):
    cfgs = [TrainConfig(split="18_4", num_envs=n, rollout_steps=5, updates_per_call=10, seed=s) for s in range(12)]
    vm = compile_program(cfgs, vmapped=True)
    ep = vm.ex.env_params
    r = vm.init(vm.keys, vm.hp, ep)
    t = best_time(vm.chunk, r, vm.hp, ep, repeats=3)
    print(json.dumps({"members": 12, "num_envs": n, "env_steps_per_s": round(12 * n * 5 * 10 / t)}))
PYEOF
timeout 240 $PY -m pytest -q -p no:cacheprovider tests/test_learning.py tests/test_sweep.py tests/test_distributed.py \
  tests/test_env.py >"$out/tests.log" 2>&1
echo "tests exit $?" >>"$out/tests.log"
