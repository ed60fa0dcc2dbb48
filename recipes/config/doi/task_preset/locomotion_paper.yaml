# task=locomotion preset=paper: whole evaluation episodes (Gymnasium's 1000 steps), 10 per skill.
preset:
  eval_steps: 1000
  eval_rollouts: 10
