#!/usr/bin/env bash
# Regenerate tests/data/sweep_reference/: four runs made alone with `python -m zson_jax.train` (their eval.json)
# and the uninterrupted 2 x 2 sweep of the same settings (each member's metrics.jsonl, eval.json,
# eval_random.json). tests/test_sweep.py compares a killed-and-resumed sweep with both; tests/test_distributed.py
# compares a two-device run's metrics with seed=0,lr=7e-4's (the one-device program's).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
TINY="split=18_4 num_envs=4 rollout_steps=5 updates_per_call=2 checkpoint_every=2 eval_episodes_per_room=2 total_episodes=100 lr_final_scale=1 entropy_floor=0 matmul_dtype=bfloat16 hide_target=0 vocab_targets=0"
TMP=$(mktemp -d)
OUT=${OUT:-tests/data/sweep_reference}
rm -rf "$OUT"
for seed in 0 1; do
  for lr in 7e-4 1e-3; do
    name="seed=$seed,lr=$lr"
    $PY -m zson_jax.train $TINY seed=$seed lr=$lr out_dir="$TMP/single/$name" > /dev/null
    mkdir -p "$OUT/single/$name"
    cp "$TMP/single/$name/eval.json" "$OUT/single/$name/"
  done
done
$PY -m zson_jax.sweep $TINY seed=0,1 lr=7e-4,1e-3 out_dir="$TMP/sweep" > /dev/null
for d in "$TMP"/sweep/*/; do
  name=$(basename "$d")
  mkdir -p "$OUT/sweep/$name"
  cp "$d"/metrics.jsonl "$d"/eval.json "$d"/eval_random.json "$OUT/sweep/$name/"
done
rm -rf "$TMP"
echo "wrote $OUT"
