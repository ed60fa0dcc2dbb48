# DOI on any task (python recipes/doi.py task=<name>; recipes/doi_solo12.py is this recipe).
# Every key, its type, default and meaning is defined in src/doi_torchrl/config.py
# (DOIRecipeConfig, TaskConfig); this file only picks the task, the method and the preset and
# sets Hydra's folders. E.g.
#   python recipes/doi.py task=solo12 preset=tiny epsilon=2 logger=none
#   python recipes/doi.py method=smodice                   # the SMODICE baseline, one policy
#   python recipes/doi.py task=minari task.offline=<id> task.expert=<id> preset=tiny
# The preset (tiny | quick | paper) sets dataset size (SOLO12) and step counts.
defaults:
  - doi_schema
  - _self_
  - task: solo12
  - method: doi
  - preset: quick
  # a task's own sizes for a preset, over the preset's (task_preset/<task>_<preset>.yaml)
  - optional task_preset@_global_: ${task}_${preset}
  - override hydra/job_logging: stdout

hydra:
  output_subdir: null     # the recipe writes its own config.json into out_dir
  run:
    dir: .
  # multirun (-m): one out_dir per job, named after the sweep's and the job's overrides
  # (src/doi_torchrl/config.py, sweep_name): the same command resumes in the same folders
  sweep:
    dir: multirun/${method}_${task.name}/${doi_sweep_name:${hydra.overrides.task}}
    subdir: ${doi_job_dirname:${hydra.overrides.task}}
  job:
    chdir: false
