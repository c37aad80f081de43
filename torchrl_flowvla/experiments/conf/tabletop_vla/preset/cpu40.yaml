# @package _global_
# One policy over all 40 tasks of suite version 2 (the object suite as LIBERO-Object builds
# it: docs/tabletop.md), the issue-32 cpu preset: 50 demos per task, 64x64 cameras, the
# 0.28M policy of preset=cpu, 16000 steps at peak lr 1e-3 under shift(4). Its cell is the
# gate table: init states 0-9 of all 40 tasks (400 episodes per fs), fs=1 against fs=10
# paired, r=10. Training time: docs/levers.md ("The object suite as LIBERO builds it").
data:
  suite_version: 2
  dart_noise: 0.1      # DART demos: +20.2 points over plain ones at fs=1 (p = 1.7e-19)
  suites: [spatial, object, goal, long]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  n_per_task: 50
schedule: "shift(4)"
train:
  steps: 16000
  batch_size: 64
  lr: 1.0e-3
  keep_every: 4000     # the checkpoints the training-time curve evaluates
closed_loop:
  suites: null         # the trained suites and tasks
  tasks: null
  init_states: 10
  fs: [1, 10]
  replan: 10
  seed: 0
  workers: 1
  videos: 2
  max_steps: null
