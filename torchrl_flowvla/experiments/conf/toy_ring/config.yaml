# 8-mode ring toy (paper Section 3, Figure 1). Paper coordinate: t=0 noise, t=1 data.
# Every field and its default is the schema's, torchrl_flowvla.experiments.flow_schemas
# (toy_ring_schema in Hydra's ConfigStore); this file picks it and a preset, which only overrides.
defaults:
  - toy_ring_schema
  - _self_
  - preset: cpu

out_dir: runs/toy_ring/${hydra:runtime.choices.preset}

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
