# Failure detection of the camera pi_0 on the four StackCube variants (issue: vision): the archived StackCube camera
# policy (64 px, keypoint stem, 400 demos, random shift, auxiliary object-position loss, 6,000 steps; 81 / 100 ID,
# benchmarks/results/camera_recipe/levers.md) adopted as pi_0, the protocol and rollouts of
# configs/detection_v3_state.yaml. The bridge Bridge-PCA reads is the trunk's pooled output over the proprioception,
# instruction and keypoint tokens (docs/camera.md).
# `tdagger bench --config configs/detection_v3_cam_stack.yaml --run-dir runs/detection_v3_cam_stack
#  --archive benchmarks/results/detection_v3_cam_stack`
name: detection_v3_cam_stack
detection_only: true
sweep_tasks: [StackCube-Red, StackCube-Green, StackCube-Size, StackCube-Green-Late]
table_tasks: []
seeds: [0]
quality: {rollouts: 30, samples: 4, tasr: false}
campaign:
  obs_mode: rgb
  camera_size: 64
  camera_stride: 1
  policy: {image_encoder: keypoints}
  demos: {episodes: 150}
  base: {checkpoint: benchmarks/results/camera_recipe/checkpoints/sc_kp400_shift4_aux1_6k}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  evaluation: {episodes: 30, id_episodes: 10}
  resources: {collectors: 2, backend: ray}
