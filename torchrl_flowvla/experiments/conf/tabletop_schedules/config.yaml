# The paper's H10 time-schedule table on the tabletop suites: one policy per schedule,
# each evaluated closed-loop at fs=1 and fs=10 on the same init states and noise.
# Paper coordinate: t=0 noise, t=1 data.
defaults:
  - _self_
  - preset: cpu

out_dir: runs/tabletop_schedules/${hydra:runtime.choices.preset}
device: cpu
logger: none
threads: 1             # per process: the training and the evaluator (see tabletop_vla)
parallel_runs: 1       # schedules trained at once, each its own process: 2 one-thread
                       # trainings ran 6.2 steps/s each here, one two-thread 9.5

schedules: [uniform, "shift(3)", "shift(4)", "shift(8)", pure_noise]
fs: [1, 10]
one_step_only: [pure_noise]   # no ordinary 10-step trajectory (the paper's pure-noise row)

train_preset: cpu      # the tabletop_vla preset each policy is trained with
data_path: data/tabletop
train_overrides: []    # more tabletop_vla overrides, e.g. ["train.steps=12000"]

closed_loop:
  suites: [spatial, object, goal, long]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  init_states: 10
  replan: 10           # r = H = 10, the paper's setting
  seed: 0
  workers: 2
  videos: 0
  max_steps: null

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
