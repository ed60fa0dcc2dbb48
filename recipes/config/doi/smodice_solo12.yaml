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
  # multirun (-m): one out_dir per job, named after the sweep's and the job's overrides
  # (src/doi_torchrl/config.py, sweep_name): the same command resumes in the same folders
  sweep:
    dir: multirun/smodice_solo12/${doi_sweep_name:${hydra.overrides.task}}
    subdir: ${doi_job_dirname:${hydra.overrides.task}}
  job:
    chdir: false
