"""Numpy core of the batched SOLO12 walk task: N simulations of one model in one process.

The N simulations are rows of a :class:`mujoco.batch.Batch` (one ``MjModel``; each row holds a
simulation's state, stepped in C). :class:`BatchedSolo12` knows nothing of torch; the TorchRL
env (:class:`~doi_torchrl.envs.Solo12Env`) and the gymnasium env wrap it.
"""

from __future__ import annotations

import mujoco
import mujoco.batch
import numpy as np

from . import _features as F
from ._config import Solo12Config
from ._model import build_model, stance_joint_angles
from .render import OffscreenRenderer

__all__ = ["BatchedSolo12", "sample_initial_states"]

_CONTACT_GEOMS = tuple(
    f"{leg}_{part}" for leg in ("FL", "FR", "HL", "HR") for part in ("foot", "knee")
)


def sample_initial_states(
    model: mujoco.MjModel,
    config: Solo12Config,
    rng: np.random.Generator | np.random.RandomState,
    n: int,
    scratch: mujoco.MjData | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Randomised initial states ``qpos [n, nq], qvel [n, nv]``.

    Stance joint angles plus uniform noise (±``init_joint_noise``), Gaussian base linear and
    angular velocity (``init_linvel_noise``, ``init_angvel_noise``), heading noise
    (±``init_yaw_noise``); the base is then lifted so that the lowest foot or knee sphere just
    touches the floor (forward kinematics per state).
    """
    scratch = scratch if scratch is not None else mujoco.MjData(model)
    qpos = np.zeros((n, model.nq))
    qvel = np.zeros((n, model.nv))
    qpos[:, 7:] = stance_joint_angles(config.stance_angle) + rng.uniform(
        -config.init_joint_noise, config.init_joint_noise, size=(n, 12)
    )
    yaw = rng.uniform(-config.init_yaw_noise, config.init_yaw_noise, size=n)
    qpos[:, 3] = np.cos(yaw / 2)
    qpos[:, 6] = np.sin(yaw / 2)
    qvel[:, 0:3] = rng.normal(0.0, config.init_linvel_noise, size=(n, 3))
    qvel[:, 3:6] = rng.normal(0.0, config.init_angvel_noise, size=(n, 3))
    geoms = [model.geom(name) for name in _CONTACT_GEOMS]
    ids = np.array([g.id for g in geoms])
    radii = model.geom_size[ids, 0]
    for i in range(n):
        scratch.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, scratch)
        lowest = np.min(scratch.geom_xpos[ids, 2] - radii)
        qpos[i, 2] = -lowest + 1e-3
    return qpos, qvel


class BatchedSolo12:
    """N SOLO12 walk simulations stepped together (numpy in, numpy out).

    Args:
        num_envs: N.
        config: task options.
        seed: seed of the numpy generator driving resets, randomisation and noise.
        num_threads: threads of the MuJoCo batch (1: the caller's only; results are identical
            at any thread count).
    """

    def __init__(
        self, num_envs: int, config: Solo12Config, seed: int | None = None, num_threads: int = 1
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.config = config
        self.model = build_model(config)
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread=num_threads)
        self.qpos = self.batch.bind("qpos")
        self.qvel = self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        self._scratch = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.stance = stance_joint_angles(config.stance_angle)
        self.step_count = np.zeros(num_envs, dtype=np.int64)
        self.last_action = np.zeros((num_envs, 12))
        self.target = np.tile(self.stance, (num_envs, 1))
        self.observation_keys: tuple[str, ...] = F.OBSERVATION_KEYS + (
            ("phase",) if config.phase_clock else ()
        )
        self.obs_dim = sum(F.FEATURE_SIZES[k] for k in self.observation_keys)
        # randomisation: per-simulation model fields, nominal values kept
        self._base_body = self.model.body("base_link").id
        if config.friction_range is not None:
            self._friction = self.batch.expand("geom_friction")
            self._nominal_friction = self.model.geom_friction[:, 0].copy()
        if config.added_mass_range is not None:
            self._mass = self.batch.expand("body_mass")
            self._nominal_mass = float(self.model.body_mass[self._base_body])
        self._diverged = np.zeros(num_envs, dtype=bool)
        self._renderer = None
        self._render_data: mujoco.MjData | None = None

    def seed(self, seed: int | None) -> None:
        """Reseed the generator of resets, randomisation and observation noise."""
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ reset / step
    def reset(self, ids: np.ndarray | None = None) -> None:
        """Reset the simulations ``ids`` (all when None) to fresh randomised initial states."""
        ids = np.arange(self.num_envs) if ids is None else np.asarray(ids, dtype=np.int64)
        if ids.size == 0:
            return
        cfg = self.config
        if cfg.friction_range is not None:
            scale = self.rng.uniform(*cfg.friction_range, size=(ids.size, 1))
            self._friction[ids, :, 0] = self._nominal_friction[None, :] * scale
        if cfg.added_mass_range is not None:
            added = self.rng.uniform(*cfg.added_mass_range, size=ids.size)
            self._mass[ids, self._base_body] = self._nominal_mass + added
        qpos, qvel = sample_initial_states(self.model, cfg, self.rng, ids.size, self._scratch)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self.target[ids] = self.stance
        self.ctrl[ids] = self.stance
        self.step_count[ids] = 0
        self.last_action[ids] = 0.0
        self._diverged[ids] = False

    def step(self, action: np.ndarray) -> None:
        """Apply ``action [N, 12]`` (clipped to [-1, 1]) for one control period."""
        cfg = self.config
        action = np.clip(action, -1.0, 1.0)
        target = self.stance + cfg.action_scale * action
        lag = cfg.lag_substeps
        try:
            if lag:
                self.ctrl[:] = self.target
                self.batch.step(nstep=lag)
            self.ctrl[:] = target
            self.batch.step(nstep=cfg.n_substeps - lag)
        except mujoco.batch.SimulationError as err:  # pragma: no cover - unstable physics
            # those simulations kept their previous state; they end as falls (observe)
            self._diverged[np.asarray(err.ids)] = True
        self.target = target
        self.last_action = action
        self.step_count += 1

    # ------------------------------------------------------------------ observations
    def observe(self) -> tuple[np.ndarray, dict[str, slice], np.ndarray]:
        """Features of the current states.

        Returns:
            ``(values, slices, fell)``: ``values [N, obs_dim + 3]`` float32 (a new array) holding
            the observation keys in order (their concatenation is ``values[:, :obs_dim]``) then
            ``base_pos``; ``slices`` maps each key (and ``"observation"``) to its columns;
            ``fell [N]`` bool, the fall test on the noise-free state (non-finite states count
            as falls). The noise-free tracking reward is kept for :meth:`reward`.
        """
        cfg = self.config
        slices = self.slices
        out = np.empty((self.num_envs, self.obs_dim + 3), dtype=np.float32)
        F.write_features(self.qpos, self.qvel, out, slices)
        out[:, slices["last_action"]] = self.last_action
        if cfg.phase_clock:
            out[:, slices["phase"]] = F.phase_clock(self.step_count, cfg)
        fell = F.fallen(out[:, slices["base_height"]], out[:, slices["gravity"]], cfg)
        fell |= self._diverged
        finite = np.isfinite(out).all(axis=1)
        if not finite.all():  # pragma: no cover - diverged physics
            out[~finite] = 0.0
            fell |= ~finite
        self._reward = F.tracking_reward(
            out[:, slices["base_linvel"]], out[:, slices["base_angvel"]], cfg
        )
        if cfg.obs_noise_std > 0:
            n_noisy = self._n_noisy
            out[:, :n_noisy] += self.rng.normal(
                0.0, cfg.obs_noise_std, size=(self.num_envs, n_noisy)
            ).astype(np.float32)
        return out, slices, fell

    @property
    def slices(self) -> dict[str, slice]:
        """Columns of each key in :meth:`observe`'s array."""
        if not hasattr(self, "_slices"):
            slices, start = {}, 0
            for key in self.observation_keys + ("base_pos",):
                slices[key] = slice(start, start + F.FEATURE_SIZES[key])
                start += F.FEATURE_SIZES[key]
            slices["observation"] = slice(0, self.obs_dim)
            self._slices = slices
            self._n_noisy = sum(F.FEATURE_SIZES[k] for k in F.NOISY_KEYS)
        return self._slices

    def reward(self) -> np.ndarray:
        """Tracking reward [N] of the state of the last :meth:`observe` (noise-free)."""
        return self._reward

    # ------------------------------------------------------------------ rendering
    def render(
        self, index: int = 0, camera: str | int = "track", width: int = 320, height: int = 240
    ) -> np.ndarray:
        """RGB frame ``[height, width, 3]`` uint8 of simulation ``index`` seen by ``camera``."""
        if not 0 <= index < self.num_envs:
            raise IndexError(f"render index {index} out of range for {self.num_envs} envs")
        r = self._renderer
        if r is None or (r.height, r.width) != (height, width):
            if r is not None:
                r.close()
            self._renderer = r = OffscreenRenderer(self.model, width=width, height=height)
            self._render_data = mujoco.MjData(self.model)
        data = self._render_data
        data.qpos[:] = self.qpos[index]
        data.qvel[:] = self.qvel[index]
        mujoco.mj_forward(self.model, data)
        return r.render(self.model, data, camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
