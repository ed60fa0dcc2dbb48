# Any pair of local Minari datasets (doi_torchrl.tasks.minari), e.g.
#   python recipes/doi.py task=minari task.offline=<D_O id> task.expert=<D_E id> \
#       task.expert_features=[0,1] task.skill_features=[0,1]
# Evaluated in the env Minari recovers from the offline dataset. Keys: TaskConfig in
# src/doi_torchrl/config.py.
name: minari
offline: ???
expert: ???
