# 8-mode ring toy (paper Section 3, Figure 1). Paper coordinate: t=0 noise, t=1 data.
defaults:
  - _self_
  - preset: cpu

out_dir: runs/toy_ring/${hydra:runtime.choices.preset}
device: cpu
threads: null           # torch threads (1 when other jobs share the CPU); not part of any hash
amp: false            # bf16 autocast (opt-in)
compile: false        # torch.compile the velocity head (opt-in)
logger: csv           # csv | wandb (offline) | none

toy:
  n_modes: 8
  radius: 4.0         # modes at radius 4 on the circle
  std: 0.5            # per-dimension std of every mode
conditions: [none, group, mode]
schedule: uniform     # any make_time_sampler spec, e.g. "beta(0.5, 1.0)", "shift(4)"

model:
  condition_dim: 32   # nn.Embedding(n_condition_values, 32)
  hidden_dim: 256
  depth: 3
  time_dim: 64

train:
  seeds: [0, 1, 2]
  n_train: 20000      # fixed training set; held-out data is drawn independently
  steps: 3000
  batch_size: 512
  lr: 1.0e-3          # cosine decay to 0, no warmup (the Trainer's warmup-cosine)
  final_lr: 0.0
  weight_decay: 0.0
  betas: [0.9, 0.999]
  clip_grad: null      # this recipe's own choice: no clipping, no EMA
  ema_decay: null
  log_every: 100

eval:
  n_heldout: 4000
  t_points: 21        # t grid: linspace(0, 1, t_points)
  n_mc: 8192          # Monte Carlo draws of x_t per condition value and t, for the oracle
  flow_steps: [1, 10]
  follow_corr: 0.9    # "follows the oracle": corr(log learned, log oracle) >= this ...
  follow_rel_gap: 0.25  # ... and median (learned - oracle) / oracle <= this

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
