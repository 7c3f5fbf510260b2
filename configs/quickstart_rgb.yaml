# The vision quickstart: the quickstart's campaign with one fixed 32 x 32 camera instead of the objects' state.
# `tdagger campaign --config configs/quickstart_rgb.yaml --run-dir runs/quickstart_rgb` (about 18 min here, README
# "Camera observations"). The policy sees the frame (vla_flow's image stem, 8-pixel patches: 16 image tokens), the
# robot's proprioception and the instruction; the scripted oracle still acts on the privileged state. Frames cost
# about 50 ms each on this CPU: rendered at every policy query, and at every step of demos and expert suffixes
# (camera_stride 1: with the default, every policy.execute steps, the base saw a fifth of the frames and the gate
# hardly fired, README).
name: quickstart_rgb
task: StackCube-Green      # OOD: the green target cube is displaced (see `tdagger tasks`)
obs_mode: rgb
camera_size: 32
camera_stride: 1
seed: 0
rounds: 1
demos:
  episodes: 150
policy:
  image_patch: 8
base:
  steps: 3000              # twice the state quickstart's: 1,500 left the camera base at 33-43 % ID success
  batch_size: 128          # a camera sample costs about 2x a state sample to train at 32 px (README: cost per step)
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
