name: bench_v3
variants: []
campaign:
  demos:
    episodes: 150
  base:
    steps: 1500
    batch_size: 256
  finetune:
    ratio:
    - 1
    - 1
  gate:
    rank: 16
    alpha: 0.05
    calibration_rollouts: 30
  collection:
    budget_policy: truncate
    condition: ood
    max_episodes: 300
  evaluation:
    episodes: 50
    id_episodes: 20
  resources:
    collectors: 2
    backend: ray
sweep_tasks:
- StackCube-Green
- StackCube-Green-Late
- PickCube-Goal-Late
table_tasks: []
seeds:
- 0
- 1
- 2
- 3
- 4
- 5
- 6
- 7
budgets:
- 100
- 200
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
  timely_t:
    acquisition:
      rule: timely_t
    fta:
      enabled: true
      tolerance: calibrated
timing_steps: []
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
  tasr: true
  references: 10
concurrent_cells: 1
switch_cost: 10.0
detection_only: false
base_checkpoints: {}
