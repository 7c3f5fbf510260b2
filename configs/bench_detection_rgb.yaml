# Failure detection of the camera pi_0 on the four StackCube variants (issue 14): configs/bench_detection.yaml with
# quickstart_rgb's camera (32 x 32, a frame at every demo step, 8-pixel patches: 16 image tokens) and its base.
# Bridge-PCA reads the bridge over state, instruction and image tokens; FIDeL reads the image patch tokens.
# `tdagger bench --config configs/bench_detection_rgb.yaml --run-dir runs/bench_detection_rgb`
name: bench_detection_rgb
detection_only: true
sweep_tasks: [StackCube-Red, StackCube-Green, StackCube-Size, StackCube-Green-Late]
seeds: [0]
quality: {rollouts: 30, samples: 4}
campaign:
  obs_mode: rgb
  camera_size: 32
  camera_stride: 1
  policy: {image_patch: 8}
  demos: {episodes: 150}
  base: {steps: 3000, batch_size: 128}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  evaluation: {episodes: 30, id_episodes: 10}
  resources: {collectors: 2, backend: ray}
