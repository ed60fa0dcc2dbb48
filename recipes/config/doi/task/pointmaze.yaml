# The PointMaze with several routes (doi_torchrl.tasks.pointmaze): D_E / D_O collected into the
# local Minari store ($MINARI_DATASETS_PATH, else outputs/minari) for (preset.data_preset,
# data_seed); c(s) and q(z|s) read the point's (x, y), the policy (x, y, vx, vy). E.g.
#   python recipes/doi.py task=pointmaze epsilon=1 num_skills=2
# Its own sizes for the quick preset (over preset/quick.yaml): task_preset/pointmaze_quick.yaml.
name: pointmaze
