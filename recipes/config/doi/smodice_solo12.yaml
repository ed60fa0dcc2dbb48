# SMODICE baseline on SOLO12 (python recipes/smodice_solo12.py): one policy imitating the expert's
# state occupancy from D_O (mostly random) and expert states only. Same presets as DOI; every key
# is defined in src/doi_torchrl/config.py (SMODICESolo12Config).
defaults:
  - smodice_solo12_schema
  - _self_
  - preset: quick
  - override hydra/job_logging: stdout

hydra:
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: multirun/smodice_solo12/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-s${seed}
  job:
    chdir: false
