#!/usr/bin/env bash
# After a full40 lever row (scripts/lever_pilots.sh with SUITES of all four) has trained and
# evaluated its cell on init states 40-49: its success-against-training-time curve (every kept
# checkpoint on the same 80 episodes: init states 40-41 of all 40 tasks, fs=1) and its gate
# table (init states 0-9 of all 40 tasks, 400 episodes per fs, fs=1 against fs=10 paired).
# Waits for the row's cell, then runs both at one torch thread; rerun to resume.
#
#     bash scripts/full40_followup.sh results/tabletop_levers/full40 base
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$1"; ROW="$2"
until ls "$ROOT/$ROW"/runs/*/closed_loop/*/results.json >/dev/null 2>&1; do sleep 60; done
RUN=$(dirname "$(dirname "$(dirname "$(ls "$ROOT/$ROW"/runs/*/closed_loop/*/results.json | head -1)")")")
ALL="[spatial,object,goal,long]"
TASKS="[0,1,2,3,4,5,6,7,8,9]"
python3 -m torchrl_flowvla.training_curve "run=$RUN" "suites=$ALL" "tasks=$TASKS" \
    "init_indices=[40,41]" "fs=[1]" threads=1
python3 -m torchrl_flowvla.evaluate "checkpoint=$RUN/policy.pt" "suites=$ALL" "tasks=$TASKS" \
    init_states=10 "fs=[1,10]" replan=10 workers=1 videos=2 threads=1 \
    "out_dir=$ROOT/gate/$ROW"
