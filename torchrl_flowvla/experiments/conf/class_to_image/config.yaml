# Class-to-image contrast (paper Section 4): a sparse condition (a class label) and a broad
# target (a 28x28 MNIST image, or 3x32x32 CIFAR-10 with cifar_dir=...). Same flow setup as
# the other recipes. Paper coordinate: t=0 noise, t=1 data.
# Every field and its default is the schema's, torchrl_flowvla.experiments.flow_schemas
# (class_to_image_schema in Hydra's ConfigStore); this file picks it and a preset, which only overrides.
defaults:
  - class_to_image_schema
  - _self_
  - preset: cpu

out_dir: runs/class_to_image/${hydra:runtime.choices.preset}

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
