"""doi_torchrl.trainers"""
