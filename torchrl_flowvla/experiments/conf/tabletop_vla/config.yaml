# Train a FlowVLAPolicy on the tabletop demos. Paper coordinate: t=0 noise, t=1 data.
defaults:
  - _self_
  - preset: cpu

out_dir: runs/tabletop_vla/${hydra:runtime.choices.preset}
device: cpu
logger: csv            # csv | wandb (offline) | none
threads: null          # torch threads; 1 when other jobs share the CPU (2 threads beside a busy
                       # process ran ~10x slower on 2 cores). Not part of the run's hash.
resume: true           # continue a cached run of the same config from its last checkpoint

data:
  path: data/tabletop  # the demo dataset (python -m torchrl_flowvla.data.tabletop_demos), or a
                       # LeRobot-format root (meta/info.json; torchrl_flowvla.data.lerobot_format)
  key_map: null        # LeRobot column -> canonical key, or a name (ours | openpi_libero |
                       # lerobot); null: physical-intelligence/libero's
                       # names (image, wrist_image, state, actions, task)
  write_if_missing: true
  suites: [spatial, object, goal, long]  # null (with tasks null): every episode of the data
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  n_per_task: 50
  image_size: 64       # what the policy is built for: a dataset of another size is refused
  resize: false        # a LeRobot dataset's cameras resized to image_size at load (OpenPI's
                       # LIBERO transform: its 256x256 frames to the model's size)
  action_dim: 4
  holdout: 0.1         # fraction of each task's episodes held out (whole episodes)
  split_seed: 0
  random_shift: 0      # training-time DrQ random shift, pixels (0: off); never at evaluation
  color_jitter: 0.0    # training-time brightness/contrast jitter, U(1-j, 1+j) (0: off)
  early_steps: 0       # decision-step weighting: each episode's first early_steps steps are
  early_weight: 1.0    # drawn early_weight times as often (0 or 1: off)

schedule: "shift(4)"   # any time schedule: uniform, "shift(3)", "shift(8)", pure_noise, ...

policy:                # FlowVLAConfig fields (action_dim, state_dim, image_size: from the data)
  H: 10
  model_action_dim: 32
  supervise_padded: false
  cameras: [image, wrist_image]
  encoder_width: 16
  tokens_per_camera: 16
  language_layers: 1
  d_model: 64
  depth: 3
  heads: 4
  mlp_dim: 256
  dropout: 0.0
  fs: 1
  normalization: quantile
  drop: []
  pooling: avg         # avg | spatial_softmax (robomimic keypoint tokens)
  film: false          # the instruction FiLM-modulates every CNN stage (LIBERO's encoder)
  language_mode: words # words | task (one token per instruction: the grounding diagnostic)

train:                 # TrainerConfig fields, plus the batch
  steps: 6000
  batch_size: 64
  lr: 3.0e-4
  final_lr: 3.0e-5
  warmup_steps: 300
  backbone_lr_mult: 1.0
  weight_decay: 1.0e-10
  clip_grad: 1.0
  ema_decay: 0.99
  grad_accum: 1
  amp: null            # bf16 (opt-in)
  compile: false       # torch.compile (opt-in)
  log_every: 50
  checkpoint_every: 500
  keep_last: 2
  keep_every: null     # also keep the checkpoints at multiples of this step (the success-
                       # against-training-time curve); not part of the run's hash
  seed: 0
  prefetch: false       # a background draw thread: measured slower on 2 cores (benchmarks/README.md)
  stop_after: null     # stop after this many steps (an interruption, for tests)

closed_loop: null      # {suites, tasks, init_states, fs, replan, seed, workers, videos}: see preset quick

eval:
  t_points: 21         # held-out fixed-time v-MSE profile on linspace(0, 1, t_points)
  heldout_samples: 512

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
