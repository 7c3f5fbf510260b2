# The built-in ID->OOD suite (`tdagger tasks`): eleven variants of three families, in the variant-file format of
# tdagger_dist/sim/variants.py. Each OOD condition is a wide distribution (boxes of 12-24 cm, yaw ranges, drawn sizes,
# drawn offsets and delays) so that a few demonstrations do not cover it; the first suite's fixed 10 cm boxes and
# offsets are configs/variants/narrow.yaml (benchmarks/results/suite_difficulty.* compares the two).
# ID is each family's default distribution (variants.FAMILIES); `ood:` overrides it.
# Ranges are [low, high] drawn uniformly per episode; metres, degrees; world frame (robot base at x = -0.615).
# Milestones (the HG-DAgger-style rule): about twice the oracle's median step to the stage in ID (measured here:
# StackCube grasp 16 / placed 31; PickCube grasp 19 / at goal ~23; StackPyramid grasp_a 18 / pair 34 / grasp_c 51).
- name: StackCube-Red
  family: stack_cube
  change: red (picked) cube anywhere in a 14 x 23 cm box 8-22 cm nearer the robot, any yaw
  affected_phases: [reach, descend, grasp]
  horizon: 120    # the oracle needs up to ~55 steps here: room for a late takeover
  ood:
    cubeA: {region: [[-0.22, -0.25], [-0.08, -0.02]], yaw_deg: [-45, 45]}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green
  family: stack_cube
  change: green (target) cube anywhere in a 22 x 14 cm box 5-19 cm beyond the ID box, any yaw
  affected_phases: [transport, lower, release]
  horizon: 100
  ood:
    cubeB: {region: [[-0.12, 0.19], [0.10, 0.33]], yaw_deg: [-45, 45]}
  milestone: {stage: placed, by_step: 55}
- name: StackCube-Size
  family: stack_cube
  change: red cube 2.2-3.2 cm wide instead of 4 cm (identity), any yaw
  affected_phases: [descend, grasp, lower, release]
  horizon: 120    # the oracle needs up to ~55 steps here: room for a late takeover
  ood:
    cubeA: {half_size: [0.011, 0.016], yaw_deg: [-45, 45]}
  milestone: {stage: grasp, by_step: 30}
- name: StackCube-Green-Late
  family: stack_cube
  change: green cube moves 12-24 cm out (y) and up to 8 cm sideways (x), 0-10 steps after the red cube is first grasped
  affected_phases: [transport, lower, release]
  horizon: 100
  trigger: {object: cubeB, stage: grasp, offset: {x: [-0.08, 0.08], y: [0.12, 0.24]}, delay: [0, 10]}
  milestone: {stage: placed, by_step: 55}
- name: PickCube-Goal
  family: pick_cube
  change: goal anywhere in a 30 x 24 cm box 2-26 cm beyond the ID box, 4-36 cm high
  affected_phases: [transport]
  horizon: 80
  ood:
    goal_site: {region: [[-0.15, 0.12], [0.15, 0.36]], height: [0.04, 0.36]}
  milestone: {stage: at_goal, by_step: 45}
- name: PickCube-Yaw
  family: pick_cube
  change: cube yaw in [20, 70] deg (folded 20-45 deg from the ID range's edge) anywhere in a 20 x 20 cm box
  affected_phases: [reach, descend, grasp]
  horizon: 80
  ood:
    cube: {region: [[-0.10, -0.15], [0.10, 0.05]], yaw_deg: [20, 70]}
  milestone: {stage: grasp, by_step: 35}
- name: PickCube-Goal-Late
  family: pick_cube
  change: goal moves 15-32 cm (y), up to 12 cm sideways and -4..+14 cm in height, 0-8 steps after the cube is first grasped
  affected_phases: [transport]
  horizon: 80
  trigger: {object: goal_site, stage: grasp, offset: {x: [-0.12, 0.12], y: [0.15, 0.32], z: [-0.04, 0.14]}, delay: [0, 8]}
  milestone: {stage: at_goal, by_step: 45}
- name: StackPyramid-Red
  family: stack_pyramid
  change: red cube anywhere in a 12 x 14 cm box 6-18 cm nearer the robot, yaw within 30 deg
  affected_phases: [reach_a, grasp_a]
  horizon: 200
  ood:
    cubeA: {region: [[-0.22, -0.28], [-0.10, -0.14]], yaw_deg: [-30, 30]}
  milestone: {stage: grasp_a, by_step: 30}
- name: StackPyramid-Green
  family: stack_pyramid
  change: green cube anywhere in a 16 x 8 cm box 4-19 cm towards the blue one
  affected_phases: [place_a]
  horizon: 200
  ood:
    cubeB: {region: [[-0.10, 0.04], [0.06, 0.12]]}
  milestone: {stage: pair, by_step: 60}
- name: StackPyramid-Blue
  family: stack_pyramid
  change: blue cube anywhere in a 12 x 18 cm box 6-18 cm nearer the robot, yaw within 30 deg
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  ood:
    cubeC: {region: [[-0.22, 0.12], [-0.10, 0.30]], yaw_deg: [-30, 30]}
  milestone: {stage: grasp_c, by_step: 90}
- name: StackPyramid-Blue-Late
  family: stack_pyramid
  change: blue cube moves 8-18 cm nearer the robot and -5..+8 cm sideways, 0-10 steps after the red-green pair completes
  affected_phases: [reach_c, grasp_c, place_c]
  horizon: 200
  trigger: {object: cubeC, stage: pair, offset: {x: [-0.18, -0.08], y: [-0.05, 0.08]}, delay: [0, 10]}
  milestone: {stage: grasp_c, by_step: 90}
