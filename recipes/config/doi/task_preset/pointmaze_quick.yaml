# task=pointmaze preset=quick: the maze's calibration, merged over preset/quick.yaml (the
# command line still overrides it), measured on the two-route maze at ε = 1, |Z| = 2.
preset:
  state_disc_steps: 2000
  smodice_steps: 4000
  doi_iterations: 120
  bc_steps: 3000
extraction:
  temperature: 0.5
  select: 3   # best of 3 BC fits per skill: one fit left a skill at the start (ε = 2, seed 2)
  # docs/pointmaze.md was measured with the best of the 3 fits, at a constant BC learning rate
  combine: best
  lr_schedule: constant
