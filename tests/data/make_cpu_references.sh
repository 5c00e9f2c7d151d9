#!/usr/bin/env bash
# Record this CPU's own reference outputs where they differ from tests/data's (made on an Intel Xeon with AMX; a
# bfloat16 product sums in another order without AMX or AVX512-BF16): into tests/data/cpu=<features>/, which the
# tests read before tests/data/. The SSNet references are made by ee98d58 (before the model interface), as
# tests/data's were; the sweep's by today's code (make_sweep_reference.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-$PWD/.venv/bin/python}
CLASS=cpu=$($PY -c 'from zson_jax.timing import cpu_info; print("-".join(cpu_info()["features"]))')
TMP=$(mktemp -d)
git worktree add --detach "$TMP/ee98d58" ee98d58 > /dev/null 2>&1
K="num_envs=4 rollout_steps=5 updates_per_call=2 checkpoint_every=2 eval_episodes_per_room=2 total_episodes=60 lr=0.0007 seed=0"
(cd "$TMP/ee98d58" &&
  PYTHONPATH=. $PY -m zson_jax.train split=18_4 matmul_dtype=bfloat16 $K out_dir="$TMP/new/ssnet_reference" > /dev/null &&
  PYTHONPATH=. $PY -m zson_jax.train split=14_8 self_attention=false partial_reward=false matmul_dtype=float32 $K \
    out_dir="$TMP/new/ssnet_reference_sa_off" > /dev/null)
git worktree remove --force "$TMP/ee98d58"
OUT="$TMP/new/sweep_reference" PY=$PY bash tests/data/make_sweep_reference.sh > /dev/null
(cd "$TMP/new" && find . \( -name metrics.jsonl -o -name eval.json -o -name eval_random.json \) | sort) | while read -r f; do
  f=${f#./}
  if [ -e "tests/data/$f" ] && ! cmp -s "$TMP/new/$f" "tests/data/$f"; then
    mkdir -p "$(dirname "tests/data/$CLASS/$f")" && cp "$TMP/new/$f" "tests/data/$CLASS/$f" && echo "tests/data/$CLASS/$f"
  fi
done
rm -rf "$TMP"
