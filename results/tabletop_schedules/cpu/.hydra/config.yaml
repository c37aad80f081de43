out_dir: results/tabletop_schedules/cpu
device: cpu
logger: none
threads: 1
parallel_runs: 2
schedules:
- uniform
- shift(3)
- shift(4)
- shift(8)
- pure_noise
fs:
- 1
- 10
one_step_only:
- pure_noise
train_preset: cpu
data_path: /tmp/demos_v2
train_overrides:
- data.tasks=[0,1]
- train.steps=16000
- train.lr=1e-3
closed_loop:
  suites:
  - spatial
  - object
  - goal
  - long
  tasks:
  - 0
  - 1
  init_states: 10
  replan: 10
  seed: 0
  workers: 2
  videos: 0
  max_steps: null
