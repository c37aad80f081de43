# @package _global_
# Train on a local LeRobot LIBERO dataset and evaluate on real LIBERO, in .venv-libero
# (scripts/setup_libero.sh: LIBERO needs mujoco<4):
#
#   .venv-libero/bin/python recipes/tabletop_vla/train.py preset=libero data.path=DIR
#
# DIR is a LeRobot root (v2.0, v2.1 or v3.0; images in parquet or mp4) in the schema of
# OpenPI's physical-intelligence/libero: image and wrist_image (already turned 180 degrees,
# as the evaluation env turns its cameras: make_libero_env's flip), an 8-D state (eef
# position, eef axis-angle, the two finger joints) and a 7-D action (delta position, delta
# axis-angle, gripper: -1 opens, +1 closes), tasks from task_index. OpenPI's LIBERO
# transforms: the cameras resized to data.image_size at load (OpenPI resizes its 256x256
# frames to 224; the CNN policy here runs at 64), actions padded to model_action_dim 32,
# H = 10 and r = 5 (OpenPI's replan_steps). Every episode of the dataset is trained on
# (data.suites/tasks null); name suites/tasks (libero_spatial, ...) to train on some.
data:
  path: null           # required: the local dataset root (data.path=DIR)
  key_map: openpi_libero
  write_if_missing: false
  suites: null
  tasks: null
  image_size: 64
  resize: true
  action_dim: 7
policy:
  H: 10
closed_loop:
  suites: [libero_spatial]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  init_states: 50
  fs: [1, 10]
  replan: 5
  seed: 0
  workers: 1
  videos: 2
  max_steps: null      # the suite's protocol limit (220 steps for libero_spatial)
