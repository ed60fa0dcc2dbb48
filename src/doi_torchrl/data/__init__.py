"""doi_torchrl.data"""
