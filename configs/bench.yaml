# The acquisition benchmark (`tdagger bench --config configs/bench.yaml --run-dir runs/bench`): every rule of the
# paper's comparison at matched retained expert-action budgets B. Cells share their family's D_ID and base policy
# and their variant's gate (see tdagger_dist/campaign/bench.py); a rerun resumes cell by cell.
#
# Sized for about 6 hours of a 2-core machine (measured 2026-12-15: a cell costs 110-200 s, most of it the 130
# evaluation episodes and fine-tuning; preparation ~3 min per variant and seed plus, per family and seed, 150 s of demos and a 1,500-step base (not timed alone)):
# 3 variants x 3 seeds x (6 rules x 2 budgets + 3 timing steps) = 135 cells. configs/bench_full.yaml is the larger
# grid (4 sweep variants, 4 budgets, Table I on all eleven; ~21 h, resumable across sessions).
name: bench
sweep_tasks: [StackCube-Green, PickCube-Yaw, StackCube-Green-Late]   # two families, static and stage-triggered
table_tasks: []                    # Table I: the sweep tasks at the Table I point
seeds: [0, 1, 2]
budgets: [100, 400]                # the sweep; Table I: the largest B at which no rule is above 90 % OOD success
timing_steps: [10, 20, 30]         # fixed takeover step k (the timing study), at the sweep's largest B; k = 0 is Offline BC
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
