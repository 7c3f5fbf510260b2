name: ratio31
variants: []
campaign:
  obs_mode: rgb
  camera_size: 64
  camera_stride: 1
  policy:
    image_encoder: keypoints
  demos:
    episodes: 150
  finetune:
    ratio:
    - 3
    - 1
    batch_size: 128
    image_shift: 4
    aux_weight: 1.0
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
- StackCube-Green-Late
table_tasks: []
seeds:
- 0
budgets:
- 100
- 200
task_budgets:
  StackCube-Green-Late:
  - 800
table_budget: null
table_threshold: 0.9
rules:
  timely:
    acquisition:
      rule: timely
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
  detection: false
  rollouts: 30
  samples: 4
  resamples: 1000
  monitors: null
  params: {}
  tasr: false
  references: 10
concurrent_cells: 1
switch_cost: 10.0
detection_only: false
base_checkpoints:
  pick_cube: benchmarks/results/camera_recipe/checkpoints/pc_kp300_shift4_aux1
  stack_cube: benchmarks/results/camera_recipe/checkpoints/sc_kp400_shift4_aux1_6k
