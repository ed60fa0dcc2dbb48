# The SOLO12 quadruped (doi_torchrl.tasks.solo12): datasets from data_dir (collected into the
# project's cache when null), projections from the top-level expert_features / skill_features.
name: solo12
