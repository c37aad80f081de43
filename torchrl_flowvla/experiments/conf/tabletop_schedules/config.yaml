# The paper's H10 time-schedule table on the tabletop suites: one policy per schedule,
# each evaluated closed-loop at fs=1 and fs=10 on the same init states and noise.
# Paper coordinate: t=0 noise, t=1 data. Every field and its default is the schema's,
# torchrl_flowvla.experiments.schema.SchedulesConfig (tabletop_schedules_schema in Hydra's
# ConfigStore); this file picks it and a preset, and the presets only override.
defaults:
  - tabletop_schedules_schema
  - _self_
  - preset: cpu

out_dir: runs/tabletop_schedules/${hydra:runtime.choices.preset}

hydra:
  run:
    dir: ${out_dir}
  job:
    name: tabletop_schedules  # the log's name (<out_dir>/tabletop_schedules.log), not the module's
    chdir: false
