#!/usr/bin/env bash
# The paper's tables at its budget: each model or ablation trained as `python -m zson_jax.train` trains it, on all
# 80 training scenes (holdout_val=false: the recipe study's held-out floorplans go back into training, as the paper
# trains), 900,000 episodes, the 40 test scenes evaluated every 100,000 episodes (preset=paper) with 500 episodes
# per room type and group (2,000 per group, twice the study's, so that issue 12's final-over-best rule reads a
# decline more than the noise of the evaluations: docs/training.md, "Choosing the recipe").
# `experiments/final_900k.sh RUN [CORE] [RUNS] [SPLIT] [SEED]`: one seed, one XLA thread pinned to CORE, into
# RUNS/final_SPLIT_RUN/seed=SEED (defaults: runs/, 14_8, seed 0). One seed a process, not three vmapped, so that
# each run finishes inside one working session: a run's checkpoints may not outlive its machine (docs/training.md).
# Resumable: run it again with the same arguments.
#   ssnet:            SSNet at the default recipe (study r35); Table 1 (14_8, 18_4), Table 2 (normal), Table 3's
#                     "SA on, PR on" (18_4)
#   ssnet_pr_off:     the same without the partial reward (Table 3's "SA on, PR off")
#   ssnet_sa_pr_off:  the same without the self-attention and the partial reward (Table 3's "SA off, PR off")
#   ssnet_paper:      SSNet at exactly the baselines' recipe (the paper's episodes: no hidden-target or vocabulary
#                     episodes), so that Table 1 separates the model from the curriculum
#   zs_baseline, mjolnir: the baselines at the same schedule (Table 1, Table 2), without SSNet's keys
# Each run spells out its keys, so that it keeps its settings (and resumes) whatever the defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: experiments/final_900k.sh ssnet|ssnet_paper|ssnet_pr_off|ssnet_sa_pr_off|zs_baseline|mjolnir [core] [runs_dir] [split] [seed]}
core=${2:-0}
runs=${3:-runs}
split=${4:-14_8}
seed=${5:-0}
schedule="lr_final_scale=0.1 lr_decay_episodes=300000 entropy_floor=0.5 stop_loss_coef=0"
ssnet="model=ssnet $schedule hide_target=0.25 hidden_partial_reward=false vocab_targets=0.5"
case "$run" in
  ssnet) extra="$ssnet" ;;
  ssnet_paper) extra="model=ssnet $schedule hide_target=0 vocab_targets=0" ;;
  ssnet_pr_off) extra="$ssnet partial_reward=false" ;;
  ssnet_sa_pr_off) extra="$ssnet partial_reward=false self_attention=false" ;;
  zs_baseline|mjolnir) extra="model=$run $schedule hide_target=0 vocab_targets=0" ;;
  *) echo "error: unknown run $run (ssnet, ssnet_paper, ssnet_pr_off, ssnet_sa_pr_off, zs_baseline, mjolnir)" >&2
     exit 2 ;;
esac
out="$runs/final_${split}_$run/seed=$seed"
resume=false
[ -f "$out/config.json" ] && resume=true
export XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
exec taskset -c "$core" "${PY:-.venv/bin/python}" -m zson_jax.train out_dir="$out" split="$split" preset=paper \
  seed="$seed" $extra holdout_val=false eval_episodes_per_room=500 eval_scenes=test resume=$resume
