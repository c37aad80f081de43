# @package _global_
# Proves every study's pipeline on tabletop_vla's ci policies (seconds each): 2 goal tasks x
# 2 init states, 40-step episodes, short lists. Its rates mean nothing.
data_path: ${schedules_dir}/data   # the schedule study's ci demos (written if missing)
long_train_dir: ${schedules_dir}/train   # the ci "long" policies are goal ones: H4 ones are
                                         # the schedule study's (cache hits)
parallel_runs: 2
closed_loop:
  suites: [goal]
  tasks: [6, 8]
  init_states: 2
  replan: 4                        # the ci policy's H is 4
  workers: 1
  max_steps: 40
long:
  suite: goal                      # the ci demos hold goal tasks only
  tasks: [6, 8]
  train_preset: ci
  train_overrides: []
conditions:
  components: [state]
horizon:
  H: [2, 4]
replan:
  r: [1, 4]
  schedules: [uniform, pure_noise]
padded:
  schedules: [uniform]
  H: 4
robustness:
  probes: [lighting, paraphrase]
shift_sweep:
  schedules: [uniform]
  horizon_H: [2]
