# Failure detection of pi_0 on the four StackCube variants, state observations: the twin of
# configs/bench_detection_rgb.yaml (same demos, rollouts and monitors; the state policy's base as in bench.yaml).
# `tdagger bench --config configs/bench_detection.yaml --run-dir runs/bench_detection`; no acquisition cell runs
# (detection_only), only each variant's preparation (D_ID and pi_0 shared by the family) and its detection tables.
name: bench_detection
detection_only: true
sweep_tasks: [StackCube-Red, StackCube-Green, StackCube-Size, StackCube-Green-Late]
seeds: [0]
quality: {rollouts: 30, samples: 4}   # per condition; every registered monitor
campaign:
  demos: {episodes: 150}
  base: {steps: 1500, batch_size: 256}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  evaluation: {episodes: 30, id_episodes: 10}   # pi_0's success, for the table; detection has its own rollouts
  resources: {collectors: 2, backend: ray}
