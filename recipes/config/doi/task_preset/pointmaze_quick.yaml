# task=pointmaze preset=quick: the maze's calibration, merged over preset/quick.yaml (the
# command line still overrides it), measured on the two-route maze at ε = 1, |Z| = 2.
preset:
  state_disc_steps: 2000
  smodice_steps: 4000
  doi_iterations: 120
  bc_steps: 3000
extraction:
  temperature: 0.5
