# Supplement C's sizes: 4000 episodes x 250 steps in each dataset. Meant for a GPU.
name: paper
data_preset: paper
batch_size: 1024
hidden: [256, 256]
disc_hidden: [256, 256]
state_disc_steps: 20000
smodice_steps: 50000
doi_iterations: 1000
steps_per_phase: {value: 50, discriminator: 50, multiplier: 50}
bc_steps: 50000
lr: 3.0e-4
skill_disc_lr: 1.0e-3
multiplier_lr: 1.0e-2
eval_rollouts: 30
eval_steps: 250
video_steps: 250
checkpoint_every: 50
