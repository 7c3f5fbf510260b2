name: detection_v3_state
variants: []
campaign:
  demos:
    episodes: 150
  base:
    steps: 1500
    batch_size: 256
  gate:
    rank: 16
    alpha: 0.05
    calibration_rollouts: 30
  evaluation:
    episodes: 30
    id_episodes: 10
  resources:
    collectors: 2
    backend: ray
sweep_tasks:
- StackCube-Red
- StackCube-Green
- StackCube-Size
- StackCube-Green-Late
- PickCube-Yaw
- PickCube-Goal
table_tasks: []
seeds:
- 0
budgets:
- 50
- 100
- 200
- 400
table_budget: null
table_threshold: 0.9
rules:
  offline_bc:
    acquisition:
      rule: offline_bc
    fta:
      enabled: false
  hg_dagger:
    acquisition:
      rule: milestone
    fta:
      enabled: false
  diff_dagger:
    acquisition:
      rule: diff_dagger
    fta:
      enabled: false
  timely_no_fta:
    acquisition:
      rule: timely
    fta:
      enabled: false
  timely:
    acquisition:
      rule: timely
    fta:
      enabled: true
      tolerance: calibrated
  timely_ref_tol:
    acquisition:
      rule: timely
    fta:
      enabled: true
      tolerance: 0.05
timing_steps:
- 0
- 10
- 20
- 30
timing_budget: null
finetune:
  steps_per_action: 2.5
  min_steps: 250
  max_steps: 1000
quality:
  detection: true
  rollouts: 30
  samples: 4
  resamples: 1000
  monitors: null
  params: {}
  tasr: false
  references: 10
concurrent_cells: 1
switch_cost: 10.0
detection_only: true
base_checkpoints: {}
