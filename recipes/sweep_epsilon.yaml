# W&B sweep: DOI on SOLO12 over the KL budget ε ∈ {0, 1, 2, 4} x seed ∈ {0, 1, 2} (12 runs).
#
# Usage (from the repository root, with the project's Python first on PATH, e.g. after
# `source .venv/bin/activate`: the agent runs `python`, not a fixed interpreter):
#
#   wandb sweep recipes/sweep_epsilon.yaml        # registers the sweep, prints <entity/project/id>
#   WANDB_MODE=online wandb agent <entity/project/id>
#
# Start one `wandb agent <id>` per machine (or per GPU, with CUDA_VISIBLE_DEVICES) to scale out:
# each agent pulls the next configuration of the grid until all 12 have run. `wandb sweep` and
# `wandb agent` need a W&B account (`wandb login`) and the network.
#
# Offline by default: the recipe logs to W&B online only when WANDB_MODE=online, WANDB_API_KEY
# is set, or `wandb login` stored a key (~/.netrc); otherwise each run is written as an offline run under
# <out_dir>/wandb/offline-run-* (upload it later with `wandb sync <that folder>`). Everything
# else the recipe writes (metrics.json, plots, videos, checkpoints, policies) lands in the run's
# out_dir, by default outputs/doi_solo12/<preset>/eps<ε>-z<Z>-a<α>-s<seed>: every grid point has
# its own directory, and re-running an interrupted configuration resumes from its checkpoint.
#
# For each configuration the agent substitutes ${env} -> /usr/bin/env, ${interpreter} -> python,
# ${program} -> recipes/doi_solo12.py and ${args_no_hyphens} -> `epsilon=<ε> seed=<s>` (Hydra
# overrides), i.e. it runs
#
#   /usr/bin/env python recipes/doi_solo12.py logger=wandb progress=false epsilon=1 seed=0
#
# Any other key of the recipe (src/doi_torchrl/config.py, DOIRecipeConfig) can be fixed for the whole
# sweep by adding it to `command` before ${args_no_hyphens}, e.g. `preset=paper`, `device=cuda`,
# `num_skills=4`, `data_dir=/shared/solo12-data` (one dataset for all agents of a machine) or, for
# a smoke test of the sweep itself, `preset=tiny`; tests/integration/test_sweep.py runs this very command
# with `preset=tiny data_dir=... out_dir=...` appended. Without a preset override the quick
# preset (CPU minutes per run) is used.
program: recipes/doi_solo12.py
method: grid
project: doi-torchrl
name: doi-solo12-epsilon
description: DOI on SOLO12, KL budget epsilon x seed (grid)
metric:                     # logged by the recipe at the end of each run
  name: eval/return_pct_expert
  goal: maximize
parameters:
  epsilon:
    values: [0, 1, 2, 4]
  seed:
    values: [0, 1, 2]
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - logger=wandb            # the recipe's W&B logger (torchrl WandbLogger), offline unless configured
  - progress=false          # no progress lines in the agents' logs
  - ${args_no_hyphens}
