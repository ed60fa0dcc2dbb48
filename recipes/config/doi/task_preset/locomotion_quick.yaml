# task=locomotion preset=quick: whole evaluation episodes (Gymnasium's 1000 steps), as D4RL's
# scores are, over preset/quick.yaml.
preset:
  eval_steps: 1000
  eval_rollouts: 5
