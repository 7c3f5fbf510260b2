# Failure detection of the state pi_0 on the four StackCube variants, PickCube-Yaw and PickCube-Goal, with the
# comparison's protocol (docs/bench.md "Detection"): W chosen on calibration rollouts, bootstrap intervals, the
# failure-within-OOD AUROC, the onset-anchored window on stage-triggered variants. The state twin of
# configs/detection_v3_cam_stack.yaml and configs/detection_v3_cam_pick.yaml (same variants, rollouts, monitors).
# `tdagger bench --config configs/detection_v3_state.yaml --run-dir runs/detection_v3_state
#  --archive benchmarks/results/detection_v3_state`
name: detection_v3_state
detection_only: true
sweep_tasks: [StackCube-Red, StackCube-Green, StackCube-Size, StackCube-Green-Late, PickCube-Yaw, PickCube-Goal]
table_tasks: []
seeds: [0]
quality: {rollouts: 30, samples: 4, tasr: false}
campaign:
  demos: {episodes: 150}
  base: {steps: 1500, batch_size: 256}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  evaluation: {episodes: 30, id_episodes: 10}
  resources: {collectors: 2, backend: ray}
