# MuJoCo locomotion from observation (doi_torchrl.tasks.locomotion): D_E one expert episode, D_O
# uniform random actions + expert episodes (SMODICE's protocol), collected into the local Minari
# store ($MINARI_DATASETS_PATH, else outputs/minari) for (task.env, preset.data_preset,
# data_seed) with the expert task.expert_policy (null: the one shipped for the env). E.g.
#   python recipes/doi.py task=locomotion task.env=Walker2d-v5 epsilon=1
# c(s) reads the whole observation; q(z|s) and SF ℓ2 the torso's height and forward velocity.
name: locomotion
env: Hopper-v5
