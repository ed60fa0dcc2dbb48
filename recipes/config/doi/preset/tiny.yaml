# Minutes on a laptop CPU: the end-to-end test preset. Numbers are too small to mean anything.
name: tiny
data_preset: tiny
batch_size: 256
hidden: [64, 64]
disc_hidden: [32, 32]
state_disc_steps: 100
smodice_steps: 150
doi_iterations: 8
steps_per_phase: {value: 5, discriminator: 5, multiplier: 5}
bc_steps: 150
lr: 3.0e-4
skill_disc_lr: 1.0e-3
multiplier_lr: 1.0e-2
eval_rollouts: 4
eval_steps: 60
video_steps: 20
checkpoint_every: 4
