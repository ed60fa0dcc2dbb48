# DOI on SOLO12 (python recipes/doi_solo12.py). Every key, its type, default and meaning is
# defined in src/doi_torchrl/config.py (DOIRecipeConfig); this file is recipes/doi.py's config
# (doi.yaml) with task=solo12 and its own folders; it only picks the task and the preset and
# sets Hydra's folders. Any key can be overridden on the command line, e.g.
#   python recipes/doi_solo12.py preset=tiny epsilon=2 num_skills=4 seed=1 logger=none
# The preset (tiny | quick | paper) sets dataset size and step counts.
defaults:
  - doi_schema
  - _self_
  - task: solo12
  - preset: quick
  - override hydra/job_logging: stdout

hydra:
  output_subdir: null     # the recipe writes its own config.json into out_dir
  run:
    dir: .
  # multirun (-m): one out_dir per job, named after the sweep's and the job's overrides
  # (src/doi_torchrl/config.py, sweep_name): the same command resumes in the same folders
  sweep:
    dir: multirun/doi_solo12/${doi_sweep_name:${hydra.overrides.task}}
    subdir: ${doi_job_dirname:${hydra.overrides.task}}
  job:
    chdir: false
