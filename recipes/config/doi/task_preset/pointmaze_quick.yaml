# task=pointmaze preset=quick: the maze's calibration, merged over preset/quick.yaml (the
# command line still overrides it), measured on the two-route maze at ε = 0 and 1, |Z| = 2.
preset:
  state_disc_steps: 2000
  smodice_steps: 4000
  doi_iterations: 120
  bc_steps: 3000
extraction:
  temperature: 0.5
  # no dropout: with SOLO12's 0.3 one skill of ε = 1, seed 1 kept its route in 77% of its
  # episodes; without it every skill keeps its own (docs/pointmaze.md)
  dropout: 0.0
