#!/usr/bin/env bash
# The competence-lever pilots of issue 24, on a development split: the spatial and object
# suites (20 tasks, 50 demos each), a fixed budget of STEPS training steps at peak lr 1e-3
# under shift(4), evaluated closed-loop at fs=1 (r=10) on init states 40-49 of every task
# (200 episodes; the gate table uses init states 0-9). Each row is a tabletop_vla run,
# cached by its config hash under results/tabletop_levers/dev/<row>/, and each evaluation a
# resumable cell; rerun to resume. Two rows run at once, one torch thread each.
#
#     bash scripts/lever_pilots.sh DATA ROW [ROW ...]      # e.g. /tmp/demos_v2 base film
#
# The same rows at the full budget on all 40 tasks (the gate's policy; still evaluated on
# init states 40-49, 400 episodes), with checkpoints kept for the training-time curve:
#
#     SUITES="[spatial,object,goal,long]" STEPS=20000 KEEP_EVERY=4000 \
#         ROOT=results/tabletop_levers/full40 bash scripts/lever_pilots.sh DATA base combo
#     python -m torchrl_flowvla.lever_table root=results/tabletop_levers/dev   # the table
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="$1"; shift
STEPS="${STEPS:-6000}"
ROOT="${ROOT:-results/tabletop_levers/dev}"
SUITES="${SUITES:-[spatial,object]}"
KEEP="${KEEP_EVERY:+train.keep_every=$KEEP_EVERY}"
CL="closed_loop={suites:null,tasks:null,init_states:10,init_indices:[40,41,42,43,44,45,46,47,48,49],fs:[1],replan:10,seed:0,workers:1,videos:2,max_steps:null}"
row_overrides() {
    case "$1" in
        base) echo "" ;;
        uniform) echo "schedule=uniform" ;;  # the gate's other half (read at fs=10)
        dart_uniform) echo "schedule=uniform" ;;  # the same, DATA a DART set (a data lever)
        aug) echo "data.random_shift=4 data.color_jitter=0.1" ;;
        film) echo "policy.film=true" ;;
        ssm) echo "policy.pooling=spatial_softmax" ;;
        task) echo "policy.language_mode=task" ;;
        nostate) echo "policy.drop=[state]" ;;  # a diagnostic: the state as a copycat shortcut
        nostate_demos100) echo "policy.drop=[state] data.n_per_task=100" ;;  # both, DATA: 100 demos
        combo) echo "data.random_shift=4 data.color_jitter=0.1 policy.film=true policy.pooling=spatial_softmax" ;;
        film_ssm) echo "policy.film=true policy.pooling=spatial_softmax" ;;
        tok64) echo "policy.tokens_per_camera=64" ;;
        wide) echo "policy.encoder_width=32 policy.d_model=128 policy.mlp_dim=512" ;;
        demos100) echo "data.n_per_task=100" ;;  # a data lever: DATA must be a 100-demo set
        dart) echo "" ;;  # a data lever: DATA must be a DART set (tabletop_demos dart_noise=0.2; 0.1 for all 40 tasks)
        early) echo "data.early_steps=10 data.early_weight=4" ;;  # decision-step weighting
        early_demos100) echo "data.early_steps=10 data.early_weight=4 data.n_per_task=100" ;;
        langkp) echo "policy.language_keypoints=4" ;;  # instruction-chosen keypoint tokens
        langkp_early) echo "policy.language_keypoints=4 data.early_steps=10 data.early_weight=4" ;;
        langkp_aux) echo "policy.language_keypoints=4 policy.aux_target_weight=1.0" ;;  # + its label
        wide_combo) echo "policy.encoder_width=32 policy.d_model=128 policy.mlp_dim=512 data.random_shift=4 data.color_jitter=0.1 policy.film=true policy.pooling=spatial_softmax" ;;
        *) echo "unknown row $1" >&2; return 2 ;;
    esac
}
for row in "$@"; do row_overrides "$row" >/dev/null; done  # every row named before any work
pids=()
for row in "$@"; do
    # shellcheck disable=SC2046
    python3 recipes/tabletop_vla/train.py preset=cpu "data.path=$DATA" "out_dir=$ROOT/$row" \
        threads=1 logger=csv "data.suites=$SUITES" "train.steps=$STEPS" train.lr=1e-3 \
        "$CL" $KEEP $(row_overrides "$row") > "$ROOT.$row.log" 2>&1 &
    pids+=($!)
    echo "[lever_pilots] $row: pid $!, log $ROOT.$row.log"
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
exit $status
