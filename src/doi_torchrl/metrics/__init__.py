"""doi_torchrl.metrics"""
