"""doi_torchrl.objectives"""
