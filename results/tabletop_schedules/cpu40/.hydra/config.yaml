out_dir: results/tabletop_schedules/cpu40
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
train_preset: cpu40
data_path: /tmp/demos_s2_dart01
train_overrides: []
closed_loop:
  suites:
  - spatial
  - object
  - goal
  - long
  tasks:
  - 0
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  - 7
  - 8
  - 9
  init_states: 10
  replan: 10
  seed: 0
  workers: 1
  videos: 0
  max_steps: null
  suite_version: null
  noise_scale: 1.0
extra_seeds:
- 1
seed_schedules:
- uniform
- shift(4)
headline:
- uniform@10
- shift(4)@1
- shift(4)@10
headline_init_states: 50
