"""doi_torchrl.collect"""
