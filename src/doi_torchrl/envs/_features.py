"""Observation features, reward and fall test of the SOLO12 walk task, vectorised in numpy.

All functions take the MuJoCo state of N simulations, ``qpos [N, 19]`` and ``qvel [N, 18]``
(free joint first: position, quaternion w-x-y-z, then the 12 joints; MuJoCo's free-joint
linear velocity is in the world frame, its angular velocity in the body frame), so the dm_control
task, the batched TorchRL env and the gymnasium env compute exactly the same numbers.
"""

from __future__ import annotations

import numpy as np

from ._config import Solo12Config

__all__ = [
    "FEATURE_SIZES",
    "OBSERVATION_KEYS",
    "features",
    "phase_clock",
    "tracking_reward",
]

#: Observation keys, in the order of their concatenation into ``"observation"``.
#: ``"phase"`` (2) is appended when ``phase_clock=True``.
OBSERVATION_KEYS: tuple[str, ...] = (
    "base_height",  # [1] base z (m), world frame
    "gravity",  # [3] unit gravity vector in the base frame (0, 0, -1 when level)
    "base_linvel",  # [3] base linear velocity (m/s), base frame: (v_x, v_y, v_z)
    "base_angvel",  # [3] base angular velocity (rad/s), base frame: (w_x, w_y, w_z)
    "joint_pos",  # [12] joint angles (rad), JOINT_NAMES order
    "joint_vel",  # [12] joint velocities (rad/s)
    "heading",  # [2] (cos yaw, sin yaw) of the base's x axis in the world xy plane
    "last_action",  # [12] the previous action (in [-1, 1]; zeros after a reset)
)
FEATURE_SIZES: dict[str, int] = {
    "base_height": 1,
    "gravity": 3,
    "base_linvel": 3,
    "base_angvel": 3,
    "joint_pos": 12,
    "joint_vel": 12,
    "heading": 2,
    "last_action": 12,
    "phase": 2,
    "base_pos": 3,
}
#: Physical features (the ones observation noise applies to).
NOISY_KEYS: tuple[str, ...] = OBSERVATION_KEYS[:6]


def rotation_matrices(quat: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrices [N, 3, 3] from unit quaternions (w, x, y, z) [N, 4]."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    r = np.empty((quat.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def write_features(
    qpos: np.ndarray, qvel: np.ndarray, out: np.ndarray, slices: dict[str, slice]
) -> None:
    """Write the physical features of N states into the columns ``slices[key]`` of
    ``out [N, D]``: the named observations but ``last_action`` / ``phase``, and ``base_pos``
    (world frame). Only the keys present in ``slices`` are written."""
    w = qpos[:, 3]
    x, y, z = qpos[:, 4], qpos[:, 5], qpos[:, 6]
    out[:, slices["base_height"]] = qpos[:, 2:3]
    g = out[:, slices["gravity"]]  # -R^T e_z = minus the world-z row of R
    g[:, 0] = 2.0 * (w * y - x * z)
    g[:, 1] = -2.0 * (y * z + w * x)
    g[:, 2] = 2.0 * (x * x + y * y) - 1.0
    # world -> base: v' = v - w t + u x t with t = 2 u x v (rotation by the inverse quaternion)
    u = qpos[:, 4:7]
    v = qvel[:, 0:3]
    t = 2.0 * _cross(u, v)
    out[:, slices["base_linvel"]] = v - w[:, None] * t + _cross(u, t)
    out[:, slices["base_angvel"]] = qvel[:, 3:6]
    out[:, slices["joint_pos"]] = qpos[:, 7:19]
    out[:, slices["joint_vel"]] = qvel[:, 6:18]
    hx = 1.0 - 2.0 * (y * y + z * z)  # R[0, 0], R[1, 0]: the body x axis in the world
    hy = 2.0 * (x * y + w * z)
    norm = np.sqrt(hx * hx + hy * hy)
    ok = norm > 1e-9
    h = out[:, slices["heading"]]
    h[:, 0] = np.where(ok, hx / np.where(ok, norm, 1.0), 1.0)
    h[:, 1] = np.where(ok, hy / np.where(ok, norm, 1.0), 0.0)
    if "base_pos" in slices:
        out[:, slices["base_pos"]] = qpos[:, 0:3]


def features(qpos: np.ndarray, qvel: np.ndarray) -> dict[str, np.ndarray]:
    """Physical features of N states as a dict of ``[N, d]`` float64 arrays (see
    :func:`write_features`)."""
    keys = NOISY_KEYS + ("heading", "base_pos")
    slices, start = {}, 0
    for key in keys:
        slices[key] = slice(start, start + FEATURE_SIZES[key])
        start += FEATURE_SIZES[key]
    out = np.empty((qpos.shape[0], start))
    write_features(qpos, qvel, out, slices)
    return {key: out[:, sl] for key, sl in slices.items()}


def phase_clock(step_count: np.ndarray, config: Solo12Config) -> np.ndarray:
    """(sin, cos)(2π f t) [N, 2] with t = step_count * control_dt (restarts with each episode)."""
    angle = 2.0 * np.pi * config.clock_frequency * config.control_dt * step_count.reshape(-1, 1)
    return np.concatenate([np.sin(angle), np.cos(angle)], axis=1)


def tracking_reward(
    base_linvel: np.ndarray, base_angvel: np.ndarray, config: Solo12Config
) -> np.ndarray:
    """Velocity-tracking reward [N]: the product of Gaussian kernels exp(-(err/σ)²) on
    v_x - command (σ_vx), v_y (σ_vy) and ω_z (σ_wz), all in the base frame; in (0, 1]."""
    ex = (base_linvel[:, 0] - config.command_vx) / config.sigma_vx
    ey = base_linvel[:, 1] / config.sigma_vy
    ez = base_angvel[:, 2] / config.sigma_wz
    return np.exp(-(ex * ex + ey * ey + ez * ez))


def fallen(base_height: np.ndarray, gravity: np.ndarray, config: Solo12Config) -> np.ndarray:
    """Fall test [N] bool: base below ``fall_height`` or tilted past ``fall_tilt_deg``
    (cos tilt = -gravity_z in the base frame)."""
    return (base_height[:, 0] < config.fall_height) | (-gravity[:, 2] < config.cos_fall_tilt)
