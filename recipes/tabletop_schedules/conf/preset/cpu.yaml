# @package _global_
# All four suites at two tasks each (8 tasks, one policy per schedule), 10 init states per
# task (80 episodes per cell). Why not all 40 tasks: a 6000-step policy over all 40 solves
# under 10% closed-loop, and success against training steps stays low through 12000 steps
# (docs/evaluation.md), while two tasks at 2500 steps each reach 96% (preset quick). About
# 20 min of training per schedule at one thread; every policy and cell is cached.
train_preset: cpu
train_overrides: ["data.tasks=[0,1]", "train.steps=8000"]
parallel_runs: 2
closed_loop:
  tasks: [0, 1]
  init_states: 10
  workers: 2
