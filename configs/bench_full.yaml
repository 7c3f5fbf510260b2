# The full acquisition benchmark: the sweep on one variant per family plus a stage-triggered one at four budgets,
# the timing study, and the Table I point on all eleven variants. ~460 cells, about 21 hours of a 2-core machine
# (see configs/bench.yaml for the per-cell cost): run it on a cluster, or resume it session by session
# (`tdagger bench --config configs/bench_full.yaml --run-dir runs/bench` continues where it stopped). It defines
# its cells as configs/bench.yaml does, so it extends a default bench's run dir: the cells both have are not rerun.
name: bench
sweep_tasks: [StackCube-Green, PickCube-Yaw, StackPyramid-Blue, StackCube-Green-Late]
table_tasks: [StackCube-Red, StackCube-Size, PickCube-Goal, PickCube-Goal-Late, StackPyramid-Red, StackPyramid-Green,
              StackPyramid-Blue-Late]
seeds: [0, 1, 2]
budgets: [50, 100, 200, 400]
timing_steps: [0, 10, 20, 30]
finetune: {steps_per_action: 2.5, min_steps: 250, max_steps: 1000}   # identical for every rule at a budget
# rules: defaults to offline_bc, hg_dagger, diff_dagger, timely_no_fta, timely (calibrated tolerance) and
# timely_ref_tol (the reference's fixed tolerance); give `rules:` (name -> campaign overrides) to change them.
campaign:                          # what every cell shares (tdagger_dist/campaign/config.py)
  demos: {episodes: 150}
  base: {steps: 1500, batch_size: 256}
  finetune: {ratio: [1, 1]}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  collection: {budget_policy: truncate, condition: ood, max_episodes: 300}
  evaluation: {episodes: 100, id_episodes: 30}   # OOD: 100 seeds leave about +-5 % standard error at 50 %
  resources: {collectors: 2, backend: ray}
