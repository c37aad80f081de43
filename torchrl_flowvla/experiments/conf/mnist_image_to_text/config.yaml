# Image-to-text MNIST (paper Section 4, appendix table). Paper coordinate: t=0 noise, t=1 data.
# Every field and its default is the schema's, torchrl_flowvla.experiments.flow_schemas
# (mnist_image_to_text_schema in Hydra's ConfigStore); this file picks it and a preset, which only overrides.
defaults:
  - mnist_image_to_text_schema
  - _self_
  - preset: cpu

out_dir: runs/mnist_image_to_text/${hydra:runtime.choices.preset}

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
