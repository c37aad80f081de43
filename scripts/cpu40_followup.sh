#!/usr/bin/env bash
# After a preset=cpu40 row (recipes/tabletop_vla/train.py preset=cpu40 out_dir=ROOT/ROW) has
# trained and evaluated its gate cell (init states 0-9 of all 40 tasks, fs=1 and fs=10): its
# success-against-training-time curve (every kept checkpoint on the same 80 episodes: init
# states 40-41 of all 40 tasks, fs=1) and its decoder diagnostic on the held-out chunks of
# DIAG_DATA (the plain demo set, so every row is diagnosed on the same observations). Waits
# for the row's cell, then runs both at one torch thread; rerun to resume.
#
#     DIAG_DATA=/tmp/demos_s2 bash scripts/cpu40_followup.sh results/tabletop_cpu40 plain
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$1"; ROW="$2"
DIAG_DATA="${DIAG_DATA:?set DIAG_DATA to the plain version-2 demo set}"
until ls "$ROOT/$ROW"/runs/*/closed_loop/*/results.json >/dev/null 2>&1; do sleep 60; done
RUN=$(dirname "$(dirname "$(dirname "$(ls "$ROOT/$ROW"/runs/*/closed_loop/*/results.json | head -1)")")")
python3 -m torchrl_flowvla.training_curve "run=$RUN" "suites=[spatial,object,goal,long]" \
    "tasks=[0,1,2,3,4,5,6,7,8,9]" "init_indices=[40,41]" "fs=[1]" suite_version=2 threads=1
python3 -m torchrl_flowvla.diagnose_decoder "checkpoint=$RUN/policy.pt" "data=$DIAG_DATA" threads=1
