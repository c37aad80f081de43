# @package _global_
# H10 cells as the schedule study's cpu preset: two tasks per suite, 10 init states each
# (80 episodes per cell). Long-suite policies: 2 long tasks, 6000 steps at peak lr 1e-3
# (about 16 min each at one thread for H10, two at once). Budget: see docs/studies.md.
closed_loop:
  tasks: [0, 1]
  init_states: 10
  workers: 2
long:
  tasks: [0, 1]
  train_preset: cpu
  train_overrides: ["train.steps=6000", "train.lr=1e-3"]
parallel_runs: 2
