# Collect the SOLO12 datasets D_E (expert states) and D_O (offline transitions), Supplement C
# analogue (docs/algorithm.md, "SOLO12 facts"). Usage:
#   python recipes/collect_solo12.py preset=tiny|quick|paper out_dir=data/solo12 seed=0 overwrite=false
# Sizes come from doi_torchrl.collect.PRESETS[preset]; set expert_transitions / offline_transitions
# / num_envs to override them. Everything below mirrors doi_torchrl.collect.DEFAULT_CONFIG.
defaults:
  - override hydra/job_logging: stdout
  - _self_

preset: quick
out_dir: data/solo12-${preset}-seed${seed}
seed: 0
overwrite: false
progress: true
plots: true
device: cpu          # where the env's tensordicts live (physics always runs on the CPU)
num_threads: 1       # MuJoCo batch threads (results identical at any count)

expert_transitions: null
offline_transitions: null
num_envs: null

composition:
  random_fraction: 0.5        # clipped Gaussian actions N(0, action_std^2)
  strong_fraction: 0.25       # gait + N(0, strong_noise_std^2) action noise
  mild_fraction: 0.125        # gait + N(0, mild_noise_std^2)
  expert_fraction: 0.00625    # 1/160, rounded to whole episodes; the gait family gets the rest
  action_std: 0.5
  strong_noise_std: 0.3
  mild_noise_std: 0.1
  random_warmup_max: 30       # random/noisy episodes first run a clean family gait U{0..max} steps
  noisy_warmup_max: 50
  heights: [0.16, 0.20, 0.24, 0.27, 0.30]               # gait family: heights x styles
  styles: [{swing_height: 0.05}, {swing_height: 0.03}]  # TrotGait kwargs per style
  expert_params: {}           # TrotGait() = the 1 m/s reference gait

env_options:                  # Solo12Env / Solo12Config options (e.g. friction_range: [0.5, 1.5])
  phase_clock: true

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
