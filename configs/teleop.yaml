# A person as the expert (docs/experts.md): two simulated robots, you on a browser page, one round.
# tdagger campaign --config configs/teleop.yaml --run-dir runs/teleop  (then open the page it prints)
# The base policy is small (minutes to train on a laptop), so the gate asks often: you will be busy.
name: teleop
task: PickCube-Goal        # pick the red cube, bring it to the green goal (OOD: the goal moves)
seed: 0
rounds: 1
demos:
  episodes: 30
base:
  steps: 300
finetune:
  steps: 200
gate:
  rank: 8
  calibration_rollouts: 10
collection:
  budget: 200              # B: retained expert actions (only successful suffixes are retained)
  max_episodes: 100
evaluation:
  episodes: 10
resources:
  backend: local           # one process; `backend: ray` lets `tdagger teleop` add pages from other processes
  collectors: 2
experts:
  kind: mixed              # you, preferred while your page is open; a 10 Hz scripted oracle when you are away
  count: 1
  allocation: priority     # the robot whose gate score exceeds gamma the most first
  on_disconnect: oracle    # close the page mid-takeover: the scripted oracle finishes that episode
  hint: true               # show the scripted oracle's suggestion on the page (set false for a blind run)
