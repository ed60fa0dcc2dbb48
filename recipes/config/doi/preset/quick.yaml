# The CPU default (`make run`): a few minutes per configuration on 2 cores.
name: quick
data_preset: quick
batch_size: 512
hidden: [256, 256]
disc_hidden: [128, 128]
# c(s), SMODICE and BC steps: measured against every per-run target (docs/RESULTS.md, "Quick preset sizes")
state_disc_steps: 2000
smodice_steps: 3000
doi_iterations: 150
steps_per_phase: {value: 20, discriminator: 20, multiplier: 20}
bc_steps: 4000
lr: 3.0e-4
skill_disc_lr: 1.0e-3
multiplier_lr: 1.0e-2
eval_rollouts: 30
eval_steps: 250
video_steps: 250
checkpoint_every: 25
