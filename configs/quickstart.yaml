# The quickstart campaign (`make demo`): StackCube-Green, 2 collectors, 2 rounds, a small budget.
# Every key not given here takes its default (tdagger_dist/campaign/config.py); the resolved tree is saved
# as <run dir>/config.yaml. Override from the command line: tdagger campaign --config ... --set rounds=3
name: quickstart
task: StackCube-Green      # OOD: the green target cube is displaced (see `tdagger tasks`)
seed: 0
rounds: 2
demos:
  episodes: 150            # D_ID: successful ID oracle demonstrations
base:                      # pi_0: behaviour cloning on D_ID
  steps: 1500
  batch_size: 256
finetune:                  # pi_{r+1} from pi_r on D_ID + corrections, 1:1 per batch
  steps: 1000
  ratio: [1, 1]
gate:
  rank: 16
  alpha: 0.05
  calibration_rollouts: 30
fta:
  enabled: true
  beta: 0.05
collection:
  budget: 1000             # B: retained expert actions per round
  budget_policy: truncate
  condition: ood
  max_episodes: 400        # a round ends here even short of B (a policy that no longer needs help rarely asks)
evaluation:
  episodes: 30             # held-out seeds per condition, the same for every policy version
resources:
  collectors: 2
