#!/usr/bin/env bash
# Issue 12's studies at the paper's budget (900,000 episodes, three seeds vmapped, evaluations every 100,000 on
# the validation and the test scenes): `experiments/recipe_900k.sh STUDY [CORE] [RUNS] [SPLIT]`, one XLA thread
# pinned to CORE (two studies side by side, one per core, go 1.4x faster than one after the other:
# docs/performance.md), into RUNS/recipe_SPLIT_STUDY (default runs/, split 14_8). Resumable: run it again with
# the same arguments. A study, two side by side: about 3-3.5 hours on a Zen 5 EPYC, about 12 on the Zen 3 EPYC of
# 2026-12-20 (about 1,200 episodes a minute per member), 15-17 on that of 2026-12-17, at the code of each date;
# longer than a session, its checkpoints carry it over only where the machine (and RUNS) is kept.
#   r9:  lr 3e-4, constant
#   r10: lr 1e-3, decayed linearly to 1e-4 over the first 300,000 episodes, then constant
#   r11: r10 with an entropy floor of 0.5 nats, evaluations every 50,000 episodes (the default since d0b1f00)
#   r12: lr 1e-3 constant with an entropy floor of 0.5 nats, evaluations every 50,000 episodes
#   r13: lr 1e-3 constant with every training episode's detection rows permuted (shuffle_rows=1), evaluations
#        every 50,000 episodes
#   r17: lr 1e-3 decayed linearly to 0 over the 900,000 episodes, with r11's entropy floor, evaluations every 50,000
#   r24: r11 with the target's row hidden in a quarter of the episodes and no partial reward in those
#        (hide_target=0.25 hidden_partial_reward=false: recipe_18_4_r21 at 100,000-150,000 episodes)
#   r25: r24 with seeds 3, 4 and 5 (does r21's setting keep every seed stopping for unseen targets beyond 0-2?)
#   r26: r11 trained without the validation scenes (holdout_val=true), so that val measures unseen rooms as test does
#   r27: r24 trained without the validation scenes (r24's lead on val, known rooms, was not seen on the test scenes)
#   r28: r27 with a failed Done rewarded -1 (failed_done_reward=-1): against the early Done that ends unseen searches
#   r29: r26 with a failed Done rewarded -1 (r26-r29: hidden episodes, the penalty, both, neither)
#   r30: r27 with training episodes of up to 100 actions (train_max_steps=100, evaluation's limit outside living rooms)
#   r31: r26 with them (r30 / r31 against r27 / r26: the early Done from the other side, a longer horizon)
#   r32: r26 with detections at any distance (detect_distance=100; success stays 1.5 m), as the released code's
#        offline detections may have been (docs/training.md, "detect_distance")
#   r33: r27 with them
#   r34: r32 with the released code's partial-reward scale (partial_reward_scale=0.1): with far detections 71% of
#        the partial reward's best cosine is in view at the start pose on average, against 43% at 1.5 m
#        (experiments/partial_reward_at_start.py), where the paper's scale pays a large reward that points nowhere
#        (a guess at r32's later take-off)
#   r35: r27 with half the training episodes seeking a vocabulary class that is none of the 22 targets
#        (vocab_targets=0.5: 77 more classes, so that the hidden episodes teach the stop without a target row
#        on many more co-occurrences than the 18 or 14 seen targets offer)
#   r36: r26 with vocab_targets=0.5 and no hidden episodes (r36 / r35 against r26 / r27: which part carries r35's gain)
#   r37: r35 with half the episodes hidden (hide_target=0.5): twice the training of the stop without a target row
#   r38: r35 with three quarters of the episodes seeking a vocabulary class (vocab_targets=0.75)
#   r39: r35 with the hidden episodes' limit at 100 actions (hidden_max_steps=100, the evaluation's outside living
#        rooms): r35's policies give up on an unseen target after 14 actions on average (how_episodes_end.py)
#   r40: r35 with the partial reward in the hidden episodes (hidden_partial_reward=true): the paper's semantic reward
#        where the stop without a target row is learnt, now that the vocabulary targets give those episodes more
#        classes (r19, without them, had seeds that never stopped)
#   r41: r40 at the released code's partial-reward scale (partial_reward_scale=0.1): the search that r40's partial
#        reward in the hidden episodes brings, with a reward too small to outbid the stop (r40's seeds at 100,000
#        episodes pass the unseen target in 51-69% of the episodes and stop there in 1-26%)
#   r42: r35 with the stop taught by supervision (stop_loss_coef=1): the cross-entropy of Done's probability against
#        the target being in view, at every training step; in the hidden episodes it asks the stop without the
#        target's row from what is in view, where r35-r41 moved their seeds along one search-or-stop trade-off
#   r43: r42 at a quarter of the weight (stop_loss_coef=0.25)
#   r44: r42 with the in-view steps weighing a tenth of the others (stop_loss_coef=0.1 stop_out_of_view_weight=10:
#        out of view as in r42, c w = 1): Done's odds a tenth of the chance's, where r42's calibrated Done, sampled,
#        ended the unseen searches after 9-19 actions
#   r45: the same at a fiftieth (stop_loss_coef=0.02 stop_out_of_view_weight=50)
#   r46: r44 with the stop loss's weight falling linearly to 0 over the first 300,000 episodes, with the learning
#        rate (stop_loss_decay_episodes=300000): r44 led r35 to 250,000 episodes and fell below it from 500,000, as
#        if its dense labels of the training rooms' poses were learnt by heart: does the early lead stay when the
#        labels end before then?
#   r47: r35 with the self-attention off (self_attention=false, the paper's Table 3 ablation "SA off"): the paper's
#        unseen SR on 18_4 drops 7.6 points without it (27.9 -> 20.3, partial reward off); r35's SSNet is at 21:
#        is its attention doing for the unseen targets what the paper's did?
#   r48: r35 with Adam's epsilon at 5e-5 (adam_eps=5e-5): on batch means 95% of the LSTM kernel's sqrt(nu_max) lie
#        under the released 1e-3, where the released code's per-episode loss sums are some 20 times larger; the
#        regime where Adam normalises each entry, rarely seen input rows included
#   r49: r35 with the partial reward off (partial_reward=false, the paper's Table 3 ablation "PR off"): r18 judged it
#        at 100,000 episodes of r11's recipe; at 900,000 of the default's, trained on all 80 scenes, the Table 3 run
#        final_18_4_ssnet_pr_off's seed 0 ended at 26.3 unseen SR on the test scenes against the default's seeds'
#        20.2-21.4: a candidate that the validation scenes alone decide on
# Each study spells out its schedule, floor and SSNet shares (hide_target, vocab_targets: the default recipe's since
# r35 became it), so that it keeps its settings (and resumes) whatever the defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
study=${1:?usage: experiments/recipe_900k.sh r9|r10|r11|r12|r13|r17|r24|r25|r26|r27|r28|r29|r30|r31|r32|r33|r34|r35|r36|r37|r38|r39|r40|r41|r42|r43|r44|r45|r46|r47|r48|r49 [core] [runs_dir] [split]}
core=${2:-0}
runs=${3:-runs}
split=${4:-14_8}
seeds=0,1,2
# building blocks: r11's schedule and floor, evaluations every 50,000, no SSNet shares, r24's hidden episodes
r11="lr_final_scale=0.1 lr_decay_episodes=300000 entropy_floor=0.5"
e50="eval_every=50000"
plain="hide_target=0 vocab_targets=0"
hidden="hide_target=0.25 hidden_partial_reward=false"
case "$study" in
  r9) extra="lr=3e-4 lr_final_scale=1 lr_decay_episodes=900000 entropy_floor=0 $plain" ;;
  r10) extra="lr_final_scale=0.1 lr_decay_episodes=300000 entropy_floor=0 $plain" ;;
  r11) extra="$r11 $e50 $plain" ;;
  r12) extra="lr_final_scale=1 lr_decay_episodes=900000 entropy_floor=0.5 $e50 $plain" ;;
  r13) extra="lr_final_scale=1 lr_decay_episodes=900000 entropy_floor=0 shuffle_rows=1 $e50 $plain" ;;
  r17) extra="lr_final_scale=0 lr_decay_episodes=900000 entropy_floor=0.5 $e50 $plain" ;;
  r24) extra="$r11 $hidden $e50 vocab_targets=0" ;;
  r25) extra="$r11 $hidden $e50 vocab_targets=0"
       seeds=3,4,5 ;;
  r26) extra="$r11 holdout_val=true $e50 $plain" ;;
  r27) extra="$r11 $hidden holdout_val=true $e50 vocab_targets=0" ;;
  r28) extra="$r11 $hidden holdout_val=true failed_done_reward=-1 $e50 vocab_targets=0" ;;
  r29) extra="$r11 holdout_val=true failed_done_reward=-1 $e50 $plain" ;;
  r30) extra="$r11 $hidden holdout_val=true train_max_steps=100 $e50 vocab_targets=0" ;;
  r31) extra="$r11 holdout_val=true train_max_steps=100 $e50 $plain" ;;
  r32) extra="$r11 holdout_val=true detect_distance=100 $e50 $plain" ;;
  r33) extra="$r11 $hidden holdout_val=true detect_distance=100 $e50 vocab_targets=0" ;;
  r34) extra="$r11 holdout_val=true detect_distance=100 partial_reward_scale=0.1 $e50 $plain" ;;
  r35) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 $e50" ;;
  r36) extra="$r11 holdout_val=true vocab_targets=0.5 $e50 hide_target=0" ;;
  r37) extra="$r11 hide_target=0.5 hidden_partial_reward=false holdout_val=true vocab_targets=0.5 $e50" ;;
  r38) extra="$r11 $hidden holdout_val=true vocab_targets=0.75 $e50" ;;
  r39) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 hidden_max_steps=100 $e50" ;;
  r40) extra="$r11 hide_target=0.25 hidden_partial_reward=true holdout_val=true vocab_targets=0.5 $e50" ;;
  r41) extra="$r11 hide_target=0.25 hidden_partial_reward=true holdout_val=true vocab_targets=0.5 partial_reward_scale=0.1 $e50" ;;
  r42) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 stop_loss_coef=1 $e50" ;;
  r43) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 stop_loss_coef=0.25 $e50" ;;
  r44) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 stop_loss_coef=0.1 stop_out_of_view_weight=10 $e50" ;;
  r45) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 stop_loss_coef=0.02 stop_out_of_view_weight=50 $e50" ;;
  r46) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 stop_loss_coef=0.1 stop_out_of_view_weight=10 stop_loss_decay_episodes=300000 $e50" ;;
  r47) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 self_attention=false $e50" ;;
  r48) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 adam_eps=5e-5 $e50" ;;
  r49) extra="$r11 $hidden holdout_val=true vocab_targets=0.5 partial_reward=false $e50" ;;
  *) echo "error: unknown study $study (r9, r10, r11, r12, r13, r17, r24, r25, r26, r27, r28, r29, r30, r31, r32, r33, r34, r35, r36, r37, r38, r39, r40, r41, r42, r43, r44, r45, r46, r47, r48, r49)" >&2; exit 2 ;;
esac
export XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
exec taskset -c "$core" "${PY:-.venv/bin/python}" -m zson_jax.sweep out_dir="$runs/recipe_${split}_$study" \
  split="$split" preset=recipe seed=$seeds $extra eval_scenes=val+test resume=true
