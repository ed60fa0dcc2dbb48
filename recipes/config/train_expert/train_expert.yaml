# A locomotion expert by SAC (python recipes/train_expert.py env=<Gymnasium id>). Every key, its
# type, default and meaning is defined in src/doi_torchrl/config.py (ExpertRecipeConfig,
# SACConfig); the preset (tiny | full) sets the SAC sizes. E.g.
#   python recipes/train_expert.py env=Walker2d-v5 seed=1
#   python recipes/train_expert.py env=Hopper-v5 preset=tiny logger=none
defaults:
  - train_expert_schema
  - _self_
  - preset: full
  - override hydra/job_logging: stdout

hydra:
  output_subdir: null     # the recipe writes its own config.json into out_dir
  run:
    dir: .
  job:
    chdir: false
