# The camera grid (docs/camera.md, "The camera grid"): does a camera gate let the policy act before it takes over
# where the state gate fires at step 0 (PickCube-Yaw), and does it beat Offline BC on a stage-triggered shift
# (StackCube-Green-Late)? The archived camera pi_0 of each family (benchmarks/results/camera_recipe/checkpoints/,
# 64 px, keypoint stem, auxiliary object-position loss) is adopted by every seed's preparation: the seeds share pi_0
# (training one costs 25-60 min of a core) and draw their own D_ID, calibration, collection and evaluation states.
# Cost, estimated from the camera quickstart (docs/camera.md; one core: collection of 500 actions 35 s, a fine-tune
# of 600 steps 3 min, 60 evaluation episodes 70 s) and the camera detection benches (a variant's preparation about
# 5 min): 80 cells x ~5 min + 10 preparations, about 7-8 hours of one core (StackCube-Green-Late's cells at B = 400
# and 800 cost more: 396-804 s each, measured beside a second shard). Results: docs/camera.md, "The camera grid".
# `tdagger bench --config configs/bench_cam.yaml --run-dir runs/bench_cam --archive benchmarks/results/bench_cam`
name: bench_cam
sweep_tasks: [PickCube-Yaw, StackCube-Green-Late]
table_tasks: []
seeds: [0, 1, 2, 3, 4]
budgets: [100, 200]
# StackCube-Green-Late's camera pi_0 fails every shifted episode (0 / 50 on seed 1) and 100-200 retained expert
# actions leave Offline BC at 1 / 50 (docs/camera.md): its sweep runs at budgets where the rules can differ.
task_budgets: {StackCube-Green-Late: [400, 800]}
timing_steps: []
rules: [offline_bc, timely_no_fta, timely, timely_t]
finetune: {steps_per_action: 2.5, min_steps: 250, max_steps: 1000}
switch_cost: 10
quality: {rollouts: 30, samples: 4, tasr: true}
base_checkpoints:
  pick_cube: benchmarks/results/camera_recipe/checkpoints/pc_kp300_shift4_aux1
  stack_cube: benchmarks/results/camera_recipe/checkpoints/sc_kp400_shift4_aux1_6k
campaign:
  obs_mode: rgb
  camera_size: 64
  camera_stride: 1
  policy: {image_encoder: keypoints}
  demos: {episodes: 150}
  finetune: {ratio: [1, 1], batch_size: 128, image_shift: 4, aux_weight: 1.0}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  collection: {budget_policy: truncate, condition: ood, max_episodes: 300}
  evaluation: {episodes: 50, id_episodes: 20}
  resources: {collectors: 2, backend: ray}
