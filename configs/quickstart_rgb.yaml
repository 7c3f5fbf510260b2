# The vision quickstart: the quickstart's campaign with one fixed 64 x 64 camera instead of the object state.
# `tdagger campaign --config configs/quickstart_rgb.yaml --run-dir runs/quickstart_rgb`. The policy sees the frame,
# the robot's proprioception and the instruction (vla_flow's image stem: 16-pixel patches, 16 image tokens); the
# scripted oracle still acts on the privileged state. Frames are rendered at the policy's query steps only (every
# policy.execute steps of demos and expert suffixes), about 50 ms each on this CPU.
name: quickstart_rgb
task: StackCube-Green      # OOD: the green target cube is displaced (see `tdagger tasks`)
obs_mode: rgb
camera_size: 64
seed: 0
rounds: 1
demos:
  episodes: 150
base:
  steps: 1500
  batch_size: 128          # a camera sample costs about 5x a state sample to train (README: cost per step)
finetune:
  steps: 1000
  batch_size: 128
  ratio: [1, 1]
gate:
  rank: 16
  alpha: 0.05
  calibration_rollouts: 30
fta:
  enabled: true
  beta: 0.05
collection:
  budget: 1000
  budget_policy: truncate
  condition: ood
  max_episodes: 400
evaluation:
  episodes: 30
resources:
  collectors: 2
