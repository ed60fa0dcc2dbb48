# SMODICE baseline on SOLO12 (python recipes/smodice_solo12.py): one policy imitating the expert's
# state occupancy from D_O (mostly random) and expert states only. Same presets as DOI.
defaults:
  - _self_
  - preset: quick
  - override hydra/job_logging: stdout

gamma: 0.99
expert_features: [[base_linvel, [0, 1]], [base_angvel, [2]]]
seed: 0
data_seed: 0
device: auto
num_threads: null      # torch CPU threads (null: torch's default); 1 is often faster on 2-core CPUs
logger: csv            # wandb | csv | none
wandb_project: doi-torchrl
out_dir: null          # default: outputs/smodice_solo12/<preset>/s<seed>
data_dir: null
overwrite: false
progress: true

hydra:
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: multirun/smodice_solo12/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-s${seed}
  job:
    chdir: false
