"""doi_torchrl.envs"""
