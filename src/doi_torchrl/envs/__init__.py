"""doi_torchrl.envs: the SOLO12 quadruped walking task (Supplement C of the paper).

- ``solo12.load("walk", **options)``: the dm_control domain (``control.Environment``).
- :class:`Solo12Env`: a batched TorchRL env (N simulations in one process).
- ``gymnasium.make("doi_torchrl/Solo12Walk-v0", **options)``: a gymnasium env (registered on
  import of this package).
- :class:`~doi_torchrl.envs.gaits.TrotGait`: the scripted reference trot and its family.
- :func:`~doi_torchrl.envs.render.write_video`, :func:`~doi_torchrl.envs.render.render_rollout`.

All constructors take the options of :class:`Solo12Config`.
"""

from .render import ensure_gl

ensure_gl()  # before any mujoco / dm_control rendering import

from . import gaits, solo12  # noqa: E402
from ._config import (  # noqa: E402
    HARDWARE_OPTIONS,
    JOINT_NAMES,
    REFERENCE_GAIT_FREQUENCY,
    SUPP_C_RANDOMIZATION,
    Solo12Config,
)
from ._features import OBSERVATION_KEYS  # noqa: E402
from .gaits import GAIT_FAMILY, TrotGait  # noqa: E402
from .gym_env import GYM_ID, Solo12GymEnv, register_gymnasium  # noqa: E402
from .render import render_rollout, write_video  # noqa: E402
from .solo12_env import Solo12Env  # noqa: E402

register_gymnasium()

__all__ = [
    "GAIT_FAMILY",
    "GYM_ID",
    "HARDWARE_OPTIONS",
    "JOINT_NAMES",
    "OBSERVATION_KEYS",
    "REFERENCE_GAIT_FREQUENCY",
    "SUPP_C_RANDOMIZATION",
    "Solo12Config",
    "Solo12Env",
    "Solo12GymEnv",
    "TrotGait",
    "gaits",
    "render_rollout",
    "solo12",
    "write_video",
]
