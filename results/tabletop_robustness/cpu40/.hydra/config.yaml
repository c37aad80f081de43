study: robustness
root: results
preset_name: ${hydra:runtime.choices.preset}
out_dir: ${root}/tabletop_${study}/${preset_name}
schedules_dir: ${root}/tabletop_schedules/${preset_name}
long_train_dir: ${root}/tabletop_horizon/${preset_name}/train
conditions_train_dir: ${root}/tabletop_conditions/${preset_name}/train
data_path: /tmp/demos_s2_dart01
device: cpu
logger: none
threads: 1
parallel_runs: 2
train_missing: true
fs:
- 1
- 10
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
  init_states: 5
  replan: 10
  seed: 0
  workers: 1
  videos: 0
  max_steps: null
  suite_version: null
  noise_scale: 1.0
long:
  suite: long
  tasks:
  - 0
  - 1
  train_preset: cpu
  train_overrides: []
conditions:
  schedule: shift(4)
  components:
  - image
  - language
  - wrist
  - state
  ways:
  - drop
  - mask
  fs:
  - 1
horizon:
  H:
  - 10
  - 20
  - 30
  - 40
  schedules:
  - uniform
  - shift(4)
replan:
  r:
  - 1
  - 2
  - 5
  - 10
  schedules:
  - uniform
  - shift(3)
  - shift(4)
  - shift(8)
  - pure_noise
  one_step_only:
  - pure_noise
padded:
  schedules:
  - uniform
  - shift(3)
  H: 10
robustness:
  schedule: shift(4)
  probes:
  - camera_shift
  - lighting
  - table_texture
  - object_colour
  - distractor
  - init_noise
  - paraphrase
  - swap_positions
  - changed_task
  position_schedules:
  - uniform
  - shift(4)
  position_init_states: 40
shift_sweep:
  schedules:
  - uniform
  - shift(3)
  - shift(4)
  - shift(8)
  horizon_H:
  - 20
profiles:
  recipes:
  - toy_ring
  - mnist_image_to_text
  - class_to_image
