# task=locomotion preset=tiny: short evaluation episodes (the tiny datasets' episodes are 100
# steps), over preset/tiny.yaml.
preset:
  eval_steps: 100
  video_steps: 0
