# The first suite (fixed 10 x 10 cm boxes and fixed offsets), kept as a variant file: the "before" of
# benchmarks/results/suite_difficulty.* (Offline BC saturates at small budgets on every one of these).
#   .venv/bin/python benchmarks/suite_difficulty.py --variants configs/variants/narrow.yaml --label narrow ...
- name: StackCube-Red-Narrow
  family: stack_cube
  change: red (picked) cube spawns 14 cm nearer the robot (x shifted by -0.14 m)
  affected_phases: [reach, descend, grasp]
  horizon: 100
  ood:
    cubeA: {region: [[-0.19, -0.15], [-0.09, -0.05]]}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green-Narrow
  family: stack_cube
  change: green (target) cube spawns 15 cm further out (y shifted by +0.15 m)
  affected_phases: [transport, lower, release]
  horizon: 100
  ood:
    cubeB: {region: [[-0.05, 0.20], [0.05, 0.30]]}
  milestone: {stage: placed, by_step: 55}
- name: StackCube-Size-Narrow
  family: stack_cube
  change: red cube is 2.8 cm instead of 4 cm wide (identity)
  affected_phases: [descend, grasp, lower, release]
  horizon: 100
  ood:
    cubeA: {half_size: 0.014}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green-Late-Narrow
  family: stack_cube
  change: green cube moves 20 cm (y +0.20 m) the moment the red cube is first grasped
  affected_phases: [transport, lower, release]
  horizon: 100
  trigger: {object: cubeB, stage: grasp, offset: {y: 0.20}}
  milestone: {stage: placed, by_step: 55}
- name: PickCube-Goal-Narrow
  family: pick_cube
  change: goal region shifted 20 cm (y +0.20 m)
  affected_phases: [transport]
  horizon: 80
  ood:
    goal_site: {region: [[-0.05, 0.20], [0.05, 0.30]]}
  milestone: {stage: at_goal, by_step: 45}
- name: PickCube-Yaw-Narrow
  family: pick_cube
  change: cube yaw in [30, 60] deg instead of [-15, 15] deg (pose)
  affected_phases: [reach, descend, grasp]
  horizon: 80
  ood:
    cube: {yaw_deg: [30, 60]}
  milestone: {stage: grasp, by_step: 35}
- name: PickCube-Goal-Late-Narrow
  family: pick_cube
  change: goal moves 30 cm (y +0.30 m) the moment the cube is first grasped
  affected_phases: [transport]
  horizon: 80
  trigger: {object: goal_site, stage: grasp, offset: {y: 0.30}}
  milestone: {stage: at_goal, by_step: 45}
- name: StackPyramid-Red-Narrow
  family: stack_pyramid
  change: red cube spawns 17 cm nearer the robot (x -0.17 m)
  affected_phases: [reach_a, grasp_a]
  horizon: 200
  ood:
    cubeA: {region: [[-0.21, -0.25], [-0.13, -0.17]]}
  milestone: {stage: grasp_a, by_step: 30}
- name: StackPyramid-Green-Narrow
  family: stack_pyramid
  change: green cube spawns 12 cm towards the blue one (y +0.12 m)
  affected_phases: [place_a]
  horizon: 200
  ood:
    cubeB: {region: [[-0.04, 0.05], [0.04, 0.13]]}
  milestone: {stage: pair, by_step: 60}
- name: StackPyramid-Blue-Narrow
  family: stack_pyramid
  change: blue cube spawns 17 cm nearer the robot (x -0.17 m)
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  ood:
    cubeC: {region: [[-0.21, 0.17], [-0.13, 0.25]]}
  milestone: {stage: grasp_c, by_step: 90}
- name: StackPyramid-Blue-Late-Narrow
  family: stack_pyramid
  change: blue cube moves 15 cm (x -0.15 m) when the red-green pair completes
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  trigger: {object: cubeC, stage: pair, offset: {x: -0.15}}
  milestone: {stage: grasp_c, by_step: 90}
