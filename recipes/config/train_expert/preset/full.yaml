# @package sac
# SAC's usual sizes for these envs (TorchRL's sota-implementations/sac defaults: 256-256
# networks, batch 256, one update per env step), within an hour of the 2-core CPU for Hopper.
name: full
total_frames: 300000
init_random_frames: 10000
frames_per_batch: 1000
utd_ratio: 1.0
batch_size: 256
buffer_size: 1000000
hidden: [256, 256]
eval_every: 10000
eval_episodes: 5
checkpoint_every: 25000
