# The vision quickstart: the quickstart's campaign with one fixed 64 x 64 camera instead of the objects' state.
# `tdagger campaign --config configs/quickstart_rgb.yaml --run-dir runs/quickstart_rgb` (from the repository's root;
# README "Camera observations", docs/camera.md "The camera quickstart"). The policy sees the frame (the keypoint
# stem: 32 spatial-softmax keypoints, 4 trunk tokens), the robot's proprioception and the instruction; the scripted
# oracle still acts on the privileged state. pi_0 is adopted, not trained: the archived StackCube camera policy
# (400 demos, random shift, the keypoints' auxiliary object-position loss, 6,000 steps of batch 128: 37 min of one
# core; 81 / 100 held-out ID episodes; its command is in its meta.json, benchmarks/camera_recipe.py retrains it).
# Frames cost about 50 ms each on this CPU: rendered at every policy query and at every step of demos and expert
# suffixes (camera_stride 1).
name: quickstart_rgb
task: StackCube-Green      # OOD: the green target cube is displaced (see `tdagger tasks`)
obs_mode: rgb
camera_size: 64
camera_stride: 1
seed: 0
rounds: 1
policy:
  image_encoder: keypoints
demos:
  episodes: 100            # D_ID: the gate is fitted on it and the fine-tune mixes it in
base:
  checkpoint: benchmarks/results/camera_recipe/checkpoints/sc_kp400_shift4_aux1_6k
finetune:
  steps: 600
  batch_size: 128
  ratio: [1, 1]
  image_shift: 4           # the base's augmentation and auxiliary loss go on in the fine-tune
  aux_weight: 1.0
gate:
  rank: 16
  alpha: 0.05
  calibration_rollouts: 30
fta:
  enabled: true
  beta: 0.05
collection:
  budget: 500
  budget_policy: truncate
  condition: ood
  max_episodes: 300
evaluation:
  episodes: 30
resources:
  collectors: 2
