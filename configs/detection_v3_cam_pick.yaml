# Failure detection of the camera pi_0 on PickCube-Yaw and PickCube-Goal (issue: vision): the archived PickCube camera
# policy (64 px, keypoint stem, 300 demos, random shift, auxiliary object-position loss; 98 / 100 ID,
# benchmarks/results/camera_recipe/levers.md) adopted as pi_0, the protocol and rollouts of
# configs/detection_v3_state.yaml. The bridge Bridge-PCA reads is the trunk's pooled output over the proprioception,
# instruction and keypoint tokens (docs/camera.md).
# `tdagger bench --config configs/detection_v3_cam_pick.yaml --run-dir runs/detection_v3_cam_pick
#  --archive benchmarks/results/detection_v3_cam_pick`
name: detection_v3_cam_pick
detection_only: true
sweep_tasks: [PickCube-Yaw, PickCube-Goal]
table_tasks: []
seeds: [0]
quality: {rollouts: 30, samples: 4, tasr: false}
campaign:
  obs_mode: rgb
  camera_size: 64
  camera_stride: 1
  policy: {image_encoder: keypoints}
  demos: {episodes: 150}
  base: {checkpoint: benchmarks/results/camera_recipe/checkpoints/pc_kp300_shift4_aux1}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  evaluation: {episodes: 30, id_episodes: 10}
  resources: {collectors: 2, backend: ray}
