# The built-in ID->OOD suite (`tdagger tasks`): eleven variants of three families, in the variant-file format of
# tdagger_dist/sim/variants.py. ID is each family's default distribution (variants.FAMILIES); `ood:` overrides it.
# Ranges are [low, high] drawn uniformly per episode; metres, degrees; world frame (robot base at x = -0.615).
# Milestones (the HG-DAgger-style rule): about twice the oracle's median step to the stage in ID (measured here:
# StackCube grasp 16 / placed 31; PickCube grasp 19 / at goal ~23; StackPyramid grasp_a 18 / pair 34 / grasp_c 51).
- name: StackCube-Red
  family: stack_cube
  change: red (picked) cube spawns 14 cm nearer the robot (x shifted by -0.14 m)
  affected_phases: [reach, descend, grasp]
  horizon: 100
  ood:
    cubeA: {region: [[-0.19, -0.15], [-0.09, -0.05]]}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green
  family: stack_cube
  change: green (target) cube spawns 15 cm further out (y shifted by +0.15 m)
  affected_phases: [transport, lower, release]
  horizon: 100
  ood:
    cubeB: {region: [[-0.05, 0.20], [0.05, 0.30]]}
  milestone: {stage: placed, by_step: 55}
- name: StackCube-Size
  family: stack_cube
  change: red cube is 2.8 cm instead of 4 cm wide (identity)
  affected_phases: [descend, grasp, lower, release]
  horizon: 100
  ood:
    cubeA: {half_size: 0.014}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green-Late
  family: stack_cube
  change: green cube moves 20 cm (y +0.20 m) the moment the red cube is first grasped
  affected_phases: [transport, lower, release]
  horizon: 100
  trigger: {object: cubeB, stage: grasp, offset: {y: 0.20}}
  milestone: {stage: placed, by_step: 55}
- name: PickCube-Goal
  family: pick_cube
  change: goal region shifted 20 cm (y +0.20 m)
  affected_phases: [transport]
  horizon: 80
  ood:
    goal_site: {region: [[-0.05, 0.20], [0.05, 0.30]]}
  milestone: {stage: at_goal, by_step: 45}
- name: PickCube-Yaw
  family: pick_cube
  change: cube yaw in [30, 60] deg instead of [-15, 15] deg (pose)
  affected_phases: [reach, descend, grasp]
  horizon: 80
  ood:
    cube: {yaw_deg: [30, 60]}
  milestone: {stage: grasp, by_step: 35}
- name: PickCube-Goal-Late
  family: pick_cube
  change: goal moves 30 cm (y +0.30 m) the moment the cube is first grasped
  affected_phases: [transport]
  horizon: 80
  trigger: {object: goal_site, stage: grasp, offset: {y: 0.30}}
  milestone: {stage: at_goal, by_step: 45}
- name: StackPyramid-Red
  family: stack_pyramid
  change: red cube spawns 17 cm nearer the robot (x -0.17 m)
  affected_phases: [reach_a, grasp_a]
  horizon: 200
  ood:
    cubeA: {region: [[-0.21, -0.25], [-0.13, -0.17]]}
  milestone: {stage: grasp_a, by_step: 30}
- name: StackPyramid-Green
  family: stack_pyramid
  change: green cube spawns 12 cm towards the blue one (y +0.12 m)
  affected_phases: [place_a]
  horizon: 200
  ood:
    cubeB: {region: [[-0.04, 0.05], [0.04, 0.13]]}
  milestone: {stage: pair, by_step: 60}
- name: StackPyramid-Blue
  family: stack_pyramid
  change: blue cube spawns 17 cm nearer the robot (x -0.17 m)
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  ood:
    cubeC: {region: [[-0.21, 0.17], [-0.13, 0.25]]}
  milestone: {stage: grasp_c, by_step: 90}
- name: StackPyramid-Blue-Late
  family: stack_pyramid
  change: blue cube moves 15 cm (x -0.15 m) when the red-green pair completes
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  trigger: {object: cubeC, stage: pair, offset: {x: -0.15}}
  milestone: {stage: grasp_c, by_step: 90}
