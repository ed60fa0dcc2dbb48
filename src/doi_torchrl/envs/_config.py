"""Options of the SOLO12 walking task: the keywords of :class:`Solo12Config`, accepted alike by
``solo12.load("walk", **options)``, ``Solo12Env(num_envs, **options)`` and
``gymnasium.make("doi_torchrl/Solo12Walk-v0", **options)`` (docs/algorithm.md, "SOLO12 facts").
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["HARDWARE_OPTIONS", "SUPP_C_RANDOMIZATION", "Solo12Config"]

LEG_NAMES: tuple[str, ...] = ("FL", "FR", "HL", "HR")
#: Actuated joints in action / ``joint_pos`` order: legs FL, FR, HL, HR x (HAA, HFE, KFE).
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEG_NAMES for j in ("HAA", "HFE", "KFE"))
#: Step frequency (Hz) of the reference trot, the default of the phase-clock observation.
REFERENCE_GAIT_FREQUENCY: float = 3.5
#: The real robot's actuator settings (the scripted trot does not reach 1 m/s with them).
HARDWARE_OPTIONS: dict[str, Any] = {"kp": 5.0, "kd": 0.1, "torque_limit": 2.5, "action_scale": 0.25}
#: Supplement C's domain randomisation, for ``Solo12Env(**SUPP_C_RANDOMIZATION)``.
SUPP_C_RANDOMIZATION: dict[str, Any] = {
    "friction_range": (0.5, 1.5),
    "added_mass_range": (-0.5, 0.5),
    "obs_noise_std": 0.01,
    "actuator_lag": 0.015,
}


@dataclasses.dataclass(frozen=True)
class Solo12Config:
    """All options of the SOLO12 walk task (keywords of every SOLO12 env constructor).

    Actuation: ``kp``, ``kd`` (PD gains, N·m/rad, N·m·s/rad), ``torque_limit`` (N·m),
    ``armature`` (kg·m²; stops the 200 Hz PD loop chattering), ``joint_damping``,
    ``action_scale`` (``target = stance + action_scale * clip(action, -1, 1)``, rad),
    ``stance_angle`` q (front HFE = +q, KFE = -2q, hind HFE = -q, KFE = +2q; 0.8 stands at
    about 0.23 m). Timing: ``sim_dt``, ``control_dt`` (a multiple of it), ``episode_length``
    (control steps; then ``truncated``). Task: ``command_vx`` (m/s, base frame), ``sigma_vx``,
    ``sigma_vy``, ``sigma_wz`` (reward kernels exp(-(err/sigma)²)), ``fall_height`` (m) and
    ``fall_tilt_deg`` (``terminated`` below / past them). Initial state: ``init_joint_noise``
    (uniform half-width, rad), ``init_linvel_noise``, ``init_angvel_noise`` (Gaussian std),
    ``init_yaw_noise`` (uniform half-width, rad). Domain randomisation (off by default):
    ``friction_range`` and ``added_mass_range`` (kg on the base; per episode), ``obs_noise_std``
    (all features but ``base_pos``), ``actuator_lag`` (s, below ``control_dt``: the previous
    target holds that long). Observation: ``phase_clock`` adds ``"phase"`` = (sin, cos)(2π f t),
    t = step_count * control_dt, f = ``phase_frequency`` (None: the reference gait's 3.5 Hz).
    """

    kp: float = 20.0
    kd: float = 0.5
    torque_limit: float = 2.5
    armature: float = 1e-3
    joint_damping: float = 0.0
    action_scale: float = 1.5
    stance_angle: float = 0.8
    sim_dt: float = 0.005
    control_dt: float = 0.02
    episode_length: int = 250
    command_vx: float = 1.0
    sigma_vx: float = 0.3
    sigma_vy: float = 0.3
    sigma_wz: float = 0.6
    fall_height: float = 0.08
    fall_tilt_deg: float = 60.0
    init_joint_noise: float = 0.1
    init_linvel_noise: float = 0.1
    init_angvel_noise: float = 0.1
    init_yaw_noise: float = 0.0
    friction_range: tuple[float, float] | None = None
    added_mass_range: tuple[float, float] | None = None
    obs_noise_std: float = 0.0
    actuator_lag: float = 0.0
    phase_clock: bool = False
    phase_frequency: float | None = None

    def __post_init__(self) -> None:
        n_sub = self.control_dt / self.sim_dt
        if self.sim_dt <= 0 or abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ValueError(
                f"control_dt={self.control_dt} must be a positive multiple of sim_dt={self.sim_dt}"
            )
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        for name in ("friction_range", "added_mass_range"):
            rng = getattr(self, name)
            if rng is not None:
                if len(rng) != 2 or not rng[0] <= rng[1]:
                    raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {rng!r}")
                object.__setattr__(self, name, (float(rng[0]), float(rng[1])))
        if self.friction_range is not None and self.friction_range[0] <= 0:
            raise ValueError(f"friction_range must be positive, got {self.friction_range!r}")
        if not 0.0 <= self.actuator_lag < self.control_dt:
            raise ValueError(
                f"actuator_lag must be in [0, control_dt={self.control_dt}), got "
                f"{self.actuator_lag}"
            )
        if self.obs_noise_std < 0:
            raise ValueError(f"obs_noise_std must be >= 0, got {self.obs_noise_std}")
        positive = ("kp", "kd", "torque_limit", "action_scale", "sigma_vx", "sigma_vy", "sigma_wz")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    @classmethod
    def from_options(cls, **options: Any) -> Solo12Config:
        """Build a config from keyword options, naming any unknown option in the error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown SOLO12 option(s) {unknown}; known options: {sorted(known)}")
        return cls(**options)

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step (the decimation)."""
        return round(self.control_dt / self.sim_dt)

    @property
    def lag_substeps(self) -> int:
        """Physics steps of each control step that still use the previous target."""
        return min(round(self.actuator_lag / self.sim_dt), self.n_substeps - 1)
