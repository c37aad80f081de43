# Train a FlowVLAPolicy on the tabletop demos. Paper coordinate: t=0 noise, t=1 data.
# Every field and its default is the schema's, torchrl_flowvla.experiments.schema
# (TabletopRunConfig, stored in Hydra's ConfigStore as tabletop_vla_schema): the policy
# section is FlowVLAConfig's fields, train is TrainerConfig's plus the batch, closed_loop is
# EvalConfig's. This file picks the schema and a preset; the presets only override.
defaults:
  - tabletop_vla_schema
  - _self_
  - preset: cpu

out_dir: runs/tabletop_vla/${hydra:runtime.choices.preset}

hydra:
  run:
    dir: ${out_dir}
  job:
    name: tabletop_vla  # the log's name (<out_dir>/tabletop_vla.log), not the module's
    chdir: false
