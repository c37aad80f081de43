# @package _global_
# Proves the pipeline: tabletop_vla's ci policies (seconds each), 2 goal tasks x 2 init
# states, 40-step episodes. Its rates mean nothing.
train_preset: ci
data_path: ${out_dir}/data
closed_loop:
  suites: [goal]
  tasks: [6, 8]
  init_states: 2
  replan: 4            # the ci policy's H is 4
  workers: 1
  max_steps: 40
schedules: [uniform, "shift(4)", pure_noise]   # what the studies' ci presets reuse
parallel_runs: 2
