# @package _global_
# The README's main job: two goal tasks that share one scene and differ only in the
# instruction ("put the red block on the plate" / "... in the basket"), trained under
# shift(4), then evaluated closed-loop at fs=1 and fs=10 on evaluation init states that no
# demo starts from. Writes its 2 x 50 demos first on a fresh machine.
threads: 1             # pinned: CPU training is not bit-identical across thread counts, so
                       # the quickstart's numbers do not depend on how many cores run it
data:
  suite_version: 1   # its committed results name version 1 (the goal suite is the same in both)
  path: data/quickstart
  suites: [goal]
  tasks: [0, 1]
  n_per_task: 50
schedule: "shift(4)"
train:
  steps: 5000
  batch_size: 64
closed_loop:
  suites: null         # the trained suites and tasks
  tasks: null
  init_states: 25
  fs: [1, 10]
  replan: 10
  seed: 0
  workers: 1
  videos: 2
  max_steps: null     # the suite's step limit
