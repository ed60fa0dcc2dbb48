"""Scripted SOLO12 gaits as TensorDict policies.

:class:`TrotGait` is an open-loop diagonal trot (docs/algorithm.md, "SOLO12 facts"): FL+HR and
FR+HL alternate; each foot follows, relative to its hip, a straight stance stroke of ``stride``
at depth ``base_height - foot_radius`` and a cycloid swing lifting ``swing_height``; the joint
targets come from two-link inverse kinematics. Nominal speed: ``stride / (duty / frequency)``.
The left and right strides are scaled by ``1 ± clip(yaw_gain·yaw + yaw_rate_gain·ω_z,
±max_correction)``, which turns the robot back towards +x. The phase is ``frequency ·
step_count · control_dt``, so it restarts on every (partial) reset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ._config import REFERENCE_GAIT_FREQUENCY, Solo12Config
from ._model import FOOT_RADIUS, SHANK_LENGTH, THIGH_LENGTH, stance_joint_angles

__all__ = ["GAIT_FAMILY", "TrotGait"]

#: Phase offsets of the legs FL, FR, HL, HR (diagonal pairs in phase).
_LEG_PHASE = (0.0, 0.5, 0.5, 0.0)
#: +1 for the left legs, -1 for the right legs.
_LEG_SIDE = (1.0, -1.0, 1.0, -1.0)
#: Knee bend sign of the IK solution: front knees KFE < 0, hind knees KFE > 0.
_KNEE_SIGN = (-1.0, -1.0, 1.0, 1.0)

#: A family of good trots with different base heights: ``TrotGait(**params)`` each, all 3.5 Hz.
GAIT_FAMILY: tuple[dict[str, float], ...] = (
    {"base_height": 0.16, "swing_height": 0.06},
    {"base_height": 0.20, "stride": 0.19, "swing_height": 0.06},
    {"base_height": 0.24},  # the reference expert, TrotGait()
    {"base_height": 0.27},
    {"base_height": 0.30},
)

_Param = float | Sequence[float] | torch.Tensor
#: The gait parameters that may differ per env (tensor buffers), besides ``action_noise``.
GAIT_PARAMS = (
    "base_height",
    "frequency",
    "stride",
    "swing_height",
    "duty",
    "yaw_gain",
    "yaw_rate_gain",
)


class TrotGait(TensorDictModuleBase):
    """Scripted diagonal trot reading ``"step_count"`` (and ``"heading"``, ``"base_angvel"``)
    and writing ``"action"`` in [-1, 1]^12 for :class:`~doi_torchrl.envs.Solo12Env`.

    Each gait parameter is a scalar or a tensor broadcastable to the batch (``[N]``: one gait
    per env): ``base_height`` (hip height in stance, m; 0.16-0.30 walk), ``frequency`` (Hz),
    ``stride`` (m), ``swing_height`` (m), ``duty`` (stance share of the cycle), ``yaw_gain``,
    ``yaw_rate_gain`` (the stride correction, clipped to ``max_correction``) and
    ``action_noise`` (std of Gaussian action noise, drawn from a generator seeded with
    ``seed``). ``control_dt``, ``action_scale``, ``stance_angle`` must match the env's
    (defaults: ``Solo12Env()``'s; :meth:`for_env` reads them from an env).
    """

    def __init__(
        self,
        base_height: _Param = 0.24,
        frequency: _Param = REFERENCE_GAIT_FREQUENCY,
        stride: _Param = 0.17,
        swing_height: _Param = 0.05,
        duty: _Param = 0.5,
        *,
        yaw_gain: _Param = 2.0,
        yaw_rate_gain: _Param = 0.0,
        max_correction: float = 0.3,
        action_noise: _Param = 0.0,
        seed: int | None = None,
        control_dt: float | None = None,
        action_scale: float | None = None,
        stance_angle: float | None = None,
    ) -> None:
        super().__init__()
        defaults = Solo12Config()
        self.in_keys = ["step_count", "heading", "base_angvel"]
        self.out_keys = ["action"]
        self.control_dt = defaults.control_dt if control_dt is None else float(control_dt)
        self.action_scale = defaults.action_scale if action_scale is None else float(action_scale)
        stance_angle = defaults.stance_angle if stance_angle is None else float(stance_angle)
        self.max_correction = float(max_correction)
        values = (base_height, frequency, stride, swing_height, duty, yaw_gain, yaw_rate_gain)
        values += (action_noise,)
        for name, value in zip((*GAIT_PARAMS, "action_noise"), values, strict=True):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32).clone())
        if not ((self.duty > 0) & (self.duty < 1)).all():
            raise ValueError(f"TrotGait: duty must be in (0, 1), got {self.duty}")
        if (self.action_noise < 0).any():
            raise ValueError(f"TrotGait: action_noise must be >= 0, got {self.action_noise}")
        self.register_buffer(
            "stance", torch.as_tensor(stance_joint_angles(stance_angle), dtype=torch.float32)
        )
        self.register_buffer("leg_phase", torch.tensor(_LEG_PHASE))
        self.register_buffer("leg_side", torch.tensor(_LEG_SIDE))
        self.register_buffer("knee_sign", torch.tensor(_KNEE_SIGN))
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))

    @classmethod
    def for_env(cls, env, **params) -> TrotGait:
        """A gait matching ``env``'s control period, action scale and stance."""
        cfg = env.config
        return cls(
            control_dt=cfg.control_dt,
            action_scale=cfg.action_scale,
            stance_angle=cfg.stance_angle,
            **params,
        )

    def joint_targets(
        self,
        step_count: torch.Tensor,
        heading: torch.Tensor | None = None,
        base_angvel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Joint angle targets ``[*B, 12]`` at ``step_count [*B, 1]``."""
        t = step_count.to(self.stance.dtype) * self.control_dt  # [*B, 1]
        p = {
            k: getattr(self, k)[..., None]
            for k in ("base_height", "frequency", "stride", "swing_height", "duty")  # [*B or 1, 1]
        }
        phase = torch.frac(p["frequency"] * t + self.leg_phase)  # [*B, 4]
        duty = p["duty"]
        stride = p["stride"]
        if heading is not None and base_angvel is not None:
            yaw = torch.atan2(heading[..., 1:2], heading[..., 0:1])
            corr = (
                self.yaw_gain[..., None] * yaw
                + self.yaw_rate_gain[..., None] * base_angvel[..., 2:3]
            )
            corr = corr.clamp(-self.max_correction, self.max_correction)
            stride = stride * (1.0 + self.leg_side * corr)  # [*B, 4]
        in_stance = phase < duty
        u = phase / duty
        s = ((phase - duty) / (1.0 - duty)).clamp(0.0, 1.0)
        two_pi = 2.0 * math.pi
        x_stance = stride * (0.5 - u)
        x_swing = stride * (-0.5 + s - torch.sin(two_pi * s) / two_pi)
        lift = p["swing_height"] * 0.5 * (1.0 - torch.cos(two_pi * s))
        x = torch.where(in_stance, x_stance, x_swing)
        depth = (p["base_height"] - FOOT_RADIUS) - torch.where(in_stance, 0.0, lift)
        # two-link IK in the sagittal plane: foot = -(l1 sin th1 + l2 sin(th1+th2),
        #                                              l1 cos th1 + l2 cos(th1+th2))
        l1, l2 = THIGH_LENGTH, SHANK_LENGTH
        d2 = x * x + depth * depth
        cos_knee = ((d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0)
        knee = self.knee_sign * torch.acos(cos_knee)
        hip = torch.atan2(-x, depth) - torch.atan2(l2 * torch.sin(knee), l1 + l2 * torch.cos(knee))
        haa = torch.zeros_like(hip)
        return torch.stack([haa, hip, knee], dim=-1).flatten(-2)  # [*B, 12]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        step_count = tensordict.get("step_count", None)
        if step_count is None:
            raise KeyError("TrotGait: the tensordict has no 'step_count' entry [*B, 1]")
        q = self.joint_targets(
            step_count, tensordict.get("heading", None), tensordict.get("base_angvel", None)
        )
        action = (q - self.stance) / self.action_scale
        if (self.action_noise > 0).any():
            noise = torch.randn(
                action.shape, generator=self.generator, dtype=action.dtype, device="cpu"
            ).to(action.device)
            action = action + noise * self.action_noise[..., None]
        tensordict.set("action", action.clamp(-1.0, 1.0))
        return tensordict
