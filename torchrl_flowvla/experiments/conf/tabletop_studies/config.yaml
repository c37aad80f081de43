# The paper's remaining VLA studies on the tabletop suites, one mode per study:
#   study=conditions | horizon | replan | padded | robustness | shift_sweep | profiles
# Every policy is a cached tabletop_vla run (keyed by its config hash) and every closed-loop
# cell a cached evaluation (keyed by its EvalConfig and label): a study resumes after a kill.
# Paper coordinate: t=0 noise, t=1 data.
# Every field and its default is the schema's, torchrl_flowvla.experiments.schema
# (StudiesConfig, tabletop_studies_schema in Hydra's ConfigStore); the presets only override.
defaults:
  - tabletop_studies_schema
  - _self_
  - preset: cpu

hydra:
  run:
    dir: ${out_dir}
  job:
    name: tabletop_studies  # the log's name (<out_dir>/tabletop_studies.log), not the module's
    chdir: false
