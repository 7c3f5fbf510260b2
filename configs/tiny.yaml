# A campaign small enough for tests and for trying a cluster: minutes, not quality.
name: tiny
task: PickCube-Goal
seed: 0
rounds: 2
demos:
  episodes: 30
base:
  steps: 300
finetune:
  steps: 60
gate:
  rank: 8
  calibration_rollouts: 6
collection:
  budget: 60
evaluation:
  episodes: 4
resources:
  collectors: 2
