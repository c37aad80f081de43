# @package _global_
# The studies on the cpu40 schedule study's policies (issue 32, section 5): one policy over
# all 40 tasks of suite version 2 (DART demos at noise 0.1). Run it with root=results (the
# schedule study's policies are in results/tabletop_schedules/cpu40) and
# data_path=<the version-2 DART set> (python -m torchrl_flowvla.data.tabletop_demos
# out=DIR n=50 suite_version=2 dart_noise=0.1). Robustness: every probe on init states 0-4
# of all 40 tasks (200 episodes per probe and fs where a probe applies to every suite), and
# layout_shuffle (LIBERO-Pro's Position) for uniform and shift(4) on init states 0-39 of the
# 10 object tasks (400 episodes per cell). The other studies have no cpu40 configuration yet.
closed_loop:
  suites: [spatial, object, goal, long]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  init_states: 5
  workers: 1
robustness:
  position_schedules: [uniform, shift(4)]
  position_init_states: 40
parallel_runs: 2
