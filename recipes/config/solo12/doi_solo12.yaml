# DOI on SOLO12 (python recipes/doi_solo12.py). Every key can be overridden on the command line,
# e.g. `python recipes/doi_solo12.py preset=tiny epsilon=2 num_skills=4 seed=1 logger=none`.
# The preset (tiny | quick | paper) sets dataset size and step counts; the keys below it are the
# method's settings, with the values measured to work on SOLO12 (see README "What to expect").
defaults:
  - _self_
  - preset: quick
  - override hydra/job_logging: stdout

# --- DOI (paper eq. 14, Algorithm 1) ---
epsilon: 1.0            # KL budget ε of every skill to the expert state-action occupancy
num_skills: 3           # |Z|
diversity_scale: 10.0   # α: weight of the diversity reward (paper: 1; 1 and 3 stay symmetric here)
info_gain_coef: 0.0     # DISDAIN bonus weight (needs ensemble_size > 1)
ensemble_size: 1        # skill-discriminator ensemble members
fixed_multiplier: null  # Supplement D: fix σ(μ_z) (1.0 = SMODICE†); null = learn μ
gamma: 0.99

# --- what the discriminators read (the projection Π, paper §4) ---
# expert classifier c(s): body-frame (v_x, v_y, ω_z), standardised with the expert data's stats
expert_features: [[base_linvel, [0, 1]], [base_angvel, [2]]]
# skill discriminator q(z|s): the state minus the expert projection (base height, vertical
# velocity, roll/pitch rates, gravity direction, joint positions), standardised with D_O's stats
skill_features: [[base_height, null], [base_linvel, [2]], [base_angvel, [0, 1]], [gravity, null], [joint_pos, null]]
# the policy and V read the full observation (the datasets include the gait-phase clock)

# --- policy extraction: weighted BC on the fixed η_z (Lemma 3.2) ---
extraction:
  mode: sample          # sample: rows drawn ∝ η_z (default) | weighted: uniform rows, loss η_z·log π
  temperature: 1.0      # η_z^τ; τ < 1 lowers variance, biased towards D_O (1 = unbiased)
  phase_clock: true     # the policy reads the gait-phase clock (sin, cos) of the observation
  select: 3             # fit this many BC seeds on 90% of D_O, keep the best held-out
                        # η-weighted log-likelihood (1: one fit on all of D_O)
  held_out: 0.1         # share of D_O held out for that selection

seed: 0
data_seed: 0
device: auto
num_threads: null      # torch CPU threads (null: torch's default); 1 is often faster on 2-core CPUs            # auto | cpu | cuda | cuda:N
logger: csv             # wandb | csv | none
wandb_project: doi-torchrl
out_dir: null           # default: outputs/doi_solo12/<preset>/eps<ε>-z<Z>-a<α>-s<seed>
data_dir: null          # default: outputs/data/solo12-<preset>-s<data_seed> (generated if absent)
overwrite: false
progress: true

hydra:
  output_subdir: null     # the recipe writes its own config.json into out_dir
  run:
    dir: .
  sweep:                  # multirun (-m): one out_dir per job
    dir: multirun/doi_solo12/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-eps${epsilon}-z${num_skills}-s${seed}
  job:
    chdir: false
