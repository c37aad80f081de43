# @package _global_
# The schedule table at full scale (issue 32, section 4): one tabletop_vla cpu40 policy per
# schedule (all 40 tasks of suite version 2, DART demos at noise 0.1, 16000 steps at peak
# lr 1e-3), each evaluated at fs=1 and fs=10 on init states 0-9 of all 40 tasks (400
# episodes per cell). data_path: the version-2 DART set (python -m
# torchrl_flowvla.data.tabletop_demos out=DIR n=50 suite_version=2 dart_noise=0.1).
train_preset: cpu40
train_overrides: []
parallel_runs: 2
closed_loop:
  suites: [spatial, object, goal, long]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  init_states: 10
  workers: 1
# a second training seed of uniform and shift(4), each evaluated on the same cells: the
# training noise the table's differences stand against
extra_seeds: [1]
seed_schedules: [uniform, shift(4)]
# the headline cells again on init states 0-49 of all 40 tasks (2000 paired episodes each)
headline: ["uniform@10", "shift(4)@1", "shift(4)@10"]
headline_init_states: 50
