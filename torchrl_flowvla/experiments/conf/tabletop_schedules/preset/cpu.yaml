# @package _global_
# All four suites at two tasks each (8 tasks, one policy per schedule), 10 init states per
# task (80 episodes per cell). Why not all 40 tasks: one policy over all 40 stays at or
# under 10% closed-loop through 12000 steps, while two tasks at 2500 steps each reach 96%
# (preset quick). 16000 steps at peak lr 1e-3: the uniform policy reaches 65.0% at fs=10
# over spatial, object and goal, over the first bar; at lr 3e-4 it reached 58.3%, just under
# (docs/evaluation.md#the-first-bar). About 45 min of training per schedule at one thread,
# two at once; every policy and cell is cached.
train_preset: cpu
train_overrides: ["data.tasks=[0,1]", "train.steps=16000", "train.lr=1e-3"]
parallel_runs: 2
closed_loop:
  tasks: [0, 1]
  init_states: 10
  workers: 2
