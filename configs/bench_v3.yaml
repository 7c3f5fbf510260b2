# The comparison that decides (`tdagger bench --config configs/bench_v3.yaml --run-dir runs/bench_v3
# --archive benchmarks/results/bench_v3`): 8 independent seeds (each its own D_ID, pi_0, calibration, collection and
# evaluation states: core.seeds), the gate rules against Offline BC and HG-DAgger, judged by paired tests over seeds
# (docs/bench.md, "Statistics").
#
# Variants: a static shift (StackCube-Green) and a stage-triggered one in each of two families
# (StackCube-Green-Late, PickCube-Goal-Late). Budgets 100 and 200: Offline BC between 30 and 80 % OOD on all three
# (docs/bench.md's difficulty table: at B = 200 64 / 57 / 69 %; PickCube-Goal-Late is at 92 % by B = 400).
# Evaluation 50 OOD + 20 ID episodes per cell: the seed-to-seed spread of bench_v2 (sd up to 40 points) dwarfs the
# 7-point binomial sd of 50 episodes at 50 %.
#
# Cost, estimated from bench_v2's measured cells (113 s at B = 100 with 130 evaluation episodes) and preparation
# (about 6 min per family and seed, 5 min per variant and seed): 240 cells x ~90 s + 16 + 24 preparations, about
# 9 hours of a 2-core machine; resumable cell by cell with --archive across sessions.
name: bench_v3
sweep_tasks: [StackCube-Green, StackCube-Green-Late, PickCube-Goal-Late]
table_tasks: []
seeds: [0, 1, 2, 3, 4, 5, 6, 7]
budgets: [100, 200]
timing_steps: []                   # no timing study (bench_v2 has it)
rules: [offline_bc, hg_dagger, timely_no_fta, timely, timely_t]
finetune: {steps_per_action: 2.5, min_steps: 250, max_steps: 1000}
switch_cost: 10                    # effort = spent expert actions + 10 per intervention (evaluation.seed_report)
campaign:
  demos: {episodes: 150}
  base: {steps: 1500, batch_size: 256}
  finetune: {ratio: [1, 1]}
  gate: {rank: 16, alpha: 0.05, calibration_rollouts: 30}
  collection: {budget_policy: truncate, condition: ood, max_episodes: 300}
  evaluation: {episodes: 50, id_episodes: 20}
  resources: {collectors: 2, backend: ray}
