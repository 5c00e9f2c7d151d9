#!/usr/bin/env bash
# All of the paper's tables as one resumable campaign: `experiments/final_campaign.sh [RUNS] [CORES] [RECORDS]`
# runs experiments/final_900k.sh for each (run, split, seed) below in this order, one job per core of CORES (default
# "0 1"), each core taking the next job that has no eval.json yet, in RUNS or among the committed records (RECORDS,
# default experiments/results), and that no live process holds. Run it again after a stop: finished jobs are
# skipped, a job stopped part way resumes from its checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs}
cores=${2:-0 1}
records=${3:-experiments/results}
jobs=()
# SSNet's runs first (about an hour a seed), then the baselines (several hours a seed at the recipe's 16 x 5: their
# LSTMs read 3,648-row kernels; docs/performance.md, "The models side by side"), each seed over the splits in turn
for seed in 0 1 2; do jobs+=("ssnet 14_8 $seed" "ssnet 18_4 $seed"); done
for seed in 0 1 2; do jobs+=("ssnet_pr_off 18_4 $seed" "ssnet_sa_pr_off 18_4 $seed"); done
for seed in 0 1 2; do jobs+=("ssnet_paper 14_8 $seed" "ssnet_paper 18_4 $seed"); done
for seed in 0 1 2; do jobs+=("ssnet_paper normal $seed"); done
for seed in 0 1 2; do jobs+=("ssnet normal $seed"); done
for run in zs_baseline mjolnir; do for seed in 0 1 2; do for split in 14_8 18_4 normal; do jobs+=("$run $split $seed"); done; done; done
mkdir -p "$runs/.claims"

claim() {  # the next job nobody finished or holds, claimed for this process ($1: the claimant's pid)
  local job run split seed f
  for job in "${jobs[@]}"; do
    read -r run split seed <<<"$job"
    [ -f "$runs/final_${split}_$run/seed=$seed/eval.json" ] && continue
    [ -f "$records/final_${split}_$run/seed=$seed/eval.json" ] && continue
    f="$runs/.claims/${run}_${split}_$seed"
    if [ -f "$f" ] && kill -0 "$(cat "$f")" 2>/dev/null; then continue; fi
    echo "$1" >"$f"
    echo "$job"
    return 0
  done
  return 1
}

worker() {  # $1: the core
  local job me=$BASHPID  # a claim lives as long as this worker
  while job=$(flock "$runs/.claims" bash -c "$(declare -p jobs runs records); $(declare -f claim); claim $me"); do
    read -r run split seed <<<"$job"
    echo "$(date -u +%FT%TZ) core $1: $run $split seed $seed"
    experiments/final_900k.sh "$run" "$1" "$runs" "$split" "$seed" \
      >>"$runs/final_${split}_${run}_seed$seed.log" 2>&1 || echo "$(date -u +%FT%TZ) core $1: $run $split seed $seed failed (see its log)"
  done
  echo "$(date -u +%FT%TZ) core $1: nothing left"
}

for core in $cores; do worker "$core" & done
wait
