# @package sac
# Seconds: the tests' preset. Its numbers mean nothing.
name: tiny
total_frames: 600
init_random_frames: 200
frames_per_batch: 100
utd_ratio: 0.5
batch_size: 64
buffer_size: 10000
hidden: [32, 32]
eval_every: 300
eval_episodes: 1
checkpoint_every: 200
