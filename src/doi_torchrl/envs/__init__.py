"""doi_torchrl.envs: the SOLO12 quadruped walking task (Supplement C of the paper) as the
dm_control domain ``solo12.load("walk")``, the batched TorchRL :class:`Solo12Env` and the
gymnasium id :data:`GYM_ID` (registered on import), all taking :class:`Solo12Config`'s options;
the scripted :class:`TrotGait` and :data:`GAIT_FAMILY`; videos. PointMaze with equal-length
routes: :mod:`doi_torchrl.envs.pointmaze`.
"""

from .render import ensure_gl

ensure_gl()  # before any mujoco / dm_control rendering import

from . import solo12  # noqa: E402
from ._config import HARDWARE_OPTIONS, SUPP_C_RANDOMIZATION, Solo12Config  # noqa: E402
from ._sim import OBSERVATION_KEYS  # noqa: E402
from .gaits import GAIT_FAMILY, TrotGait  # noqa: E402
from .render import render_rollout, write_video  # noqa: E402
from .solo12_env import GYM_ID, Solo12Env, register_gymnasium  # noqa: E402

register_gymnasium()

__all__ = [
    "GAIT_FAMILY",
    "GYM_ID",
    "HARDWARE_OPTIONS",
    "OBSERVATION_KEYS",
    "SUPP_C_RANDOMIZATION",
    "Solo12Config",
    "Solo12Env",
    "TrotGait",
    "render_rollout",
    "solo12",
    "write_video",
]
