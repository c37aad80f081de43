# The paper's remaining VLA studies on the tabletop suites, one mode per study:
#   study=conditions | horizon | replan | padded | robustness | shift_sweep | profiles
# Every policy is a cached tabletop_vla run (keyed by its config hash) and every closed-loop
# cell a cached evaluation (keyed by its EvalConfig and label): a study resumes after a kill.
# Paper coordinate: t=0 noise, t=1 data.
defaults:
  - _self_
  - preset: cpu

study: conditions
root: runs                         # every study and recipe writes under <root>/<name>/<preset>
preset_name: ${hydra:runtime.choices.preset}
out_dir: ${root}/tabletop_${study}/${preset_name}
schedules_dir: ${root}/tabletop_schedules/${preset_name}   # the schedule study's policies
long_train_dir: ${root}/tabletop_horizon/${preset_name}/train   # long-suite policies
conditions_train_dir: ${root}/tabletop_conditions/${preset_name}/train   # drop policies
                                   # (policy folders do not follow out_dir, where reports go)
data_path: data/tabletop
device: cpu
logger: none
threads: 1                         # per process (the trainings and the evaluator)
parallel_runs: 1                   # trainings at once, each its own process
train_missing: true                # false: train nothing, report what is cached (a study
                                   # spanning sessions; conditions lists the rest as pending)

fs: [1, 10]
closed_loop:                       # the H10 cells (policies of the schedule study)
  suites: [spatial, object, goal, long]
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  init_states: 10
  replan: 10                       # r = H = 10, the paper's setting
  seed: 0
  workers: 2
  videos: 0
  max_steps: null

long:                              # the long-suite policies (horizon, padded)
  suite: long
  tasks: [0, 1]
  train_preset: cpu
  train_overrides: []              # more tabletop_vla overrides for them

conditions:                        # the H10 shift(4) policy with one component removed
  schedule: "shift(4)"
  components: [image, language, wrist, state]
  ways: [drop, mask]               # drop: trained without it; mask: masked at evaluation
  fs: [1]                          # the paper's table is one-step
horizon:
  H: [10, 20, 30, 40]
  schedules: [uniform, "shift(4)"]
replan:
  r: [1, 2, 5, 10]
  schedules: [uniform, "shift(3)", "shift(4)", "shift(8)", pure_noise]
  one_step_only: [pure_noise]
padded:
  schedules: [uniform, "shift(3)"]
  H: 10
robustness:
  schedule: "shift(4)"
  probes: [camera_shift, lighting, table_texture, object_colour, distractor, init_noise,
           paraphrase, swap_positions, changed_task]
shift_sweep:
  schedules: [uniform, "shift(3)", "shift(4)", "shift(8)"]   # H10, from the schedule study
  horizon_H: [20]                  # and these long-suite horizon policies
profiles:
  recipes: [toy_ring, mnist_image_to_text, class_to_image]   # read from <root>/<name>/<preset>

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
