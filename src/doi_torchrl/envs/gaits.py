"""Scripted SOLO12 gaits as TensorDict policies.

:class:`TrotGait` is an open-loop diagonal trot (docs/algorithm.md, "SOLO12 facts"): FL+HR and
FR+HL alternate, duty factor 0.5; each foot follows, relative to its hip in the sagittal plane,
a straight stance stroke of length ``stride`` backwards at depth ``base_height - foot_radius``
and a cycloid swing forward that lifts ``swing_height``; joint targets come from the two-link
inverse kinematics (thigh and shank 0.16 m, front knees bent backward, hind knees forward, as the
stance). The trot's nominal speed is ``stride / (duty / frequency)`` = 2·stride·frequency.

A small closed-loop term keeps it straight: the left and right strides are scaled by
``1 ± clip(yaw_gain·yaw + yaw_rate_gain·ω_z, ±max_correction)`` (yaw from ``"heading"``,
ω_z from ``"base_angvel"``), which turns the robot back towards +x.

The policy is a pure function of the tensordict: the phase is ``frequency · step_count ·
control_dt``, so it restarts on every (partial) reset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ._config import REFERENCE_GAIT_FREQUENCY, Solo12Config
from ._model import FOOT_RADIUS, SHANK_LENGTH, THIGH_LENGTH, stance_joint_angles
from .solo12_env import Solo12Env

__all__ = ["GAIT_FAMILY", "TrotGait"]

#: Phase offsets of the legs FL, FR, HL, HR (diagonal pairs in phase).
_LEG_PHASE = (0.0, 0.5, 0.5, 0.0)
#: +1 for the left legs, -1 for the right legs.
_LEG_SIDE = (1.0, -1.0, 1.0, -1.0)
#: Knee bend sign of the IK solution: front knees KFE < 0, hind knees KFE > 0.
_KNEE_SIGN = (-1.0, -1.0, 1.0, 1.0)

#: A family of good trots with different base heights (the diversity of the datasets):
#: ``TrotGait(**params)`` for each entry, all at 3.5 Hz (``python -m doi_torchrl.envs.gaits``
#: prints their speeds).
GAIT_FAMILY: tuple[dict[str, float], ...] = (
    {"base_height": 0.16, "swing_height": 0.06},
    {"base_height": 0.20, "stride": 0.19, "swing_height": 0.06},
    {"base_height": 0.24},  # the reference expert, TrotGait()
    {"base_height": 0.27},
    {"base_height": 0.30},
)

_Param = float | Sequence[float] | torch.Tensor


class TrotGait(TensorDictModuleBase):
    """Scripted diagonal trot reading ``"step_count"`` (and ``"heading"``, ``"base_angvel"``)
    and writing ``"action"`` in [-1, 1]^12 for :class:`~doi_torchrl.envs.Solo12Env`.

    Every gait parameter may be a scalar or a tensor broadcastable to the batch (e.g. ``[N]``
    for one gait per env of a batched env).

    Args:
        base_height: hip height above the floor during stance (m); 0.16-0.30 walk.
        frequency: gait cycles per second (Hz).
        stride: stance stroke length (m); nominal speed 2·stride·frequency.
        swing_height: foot lift of the cycloid swing (m).
        duty: fraction of the cycle a foot is on the ground.
        yaw_gain, yaw_rate_gain, max_correction: the left/right stride correction.
        action_noise: std of Gaussian noise added to the action (then clipped to [-1, 1]).
        seed: seed of the noise generator (a ``torch.Generator`` is made from it);
            ``generator`` overrides it.
        control_dt, action_scale, stance_angle: must match the env's options (defaults match
            ``Solo12Env()``); :meth:`for_env` reads them from an env.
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
        generator: torch.Generator | None = None,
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
        for name, value in (
            ("base_height", base_height),
            ("frequency", frequency),
            ("stride", stride),
            ("swing_height", swing_height),
            ("duty", duty),
            ("yaw_gain", yaw_gain),
            ("yaw_rate_gain", yaw_rate_gain),
            ("action_noise", action_noise),
        ):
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
        if generator is None and seed is not None:
            generator = torch.Generator().manual_seed(int(seed))
        self.generator = generator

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

    @property
    def nominal_speed(self) -> torch.Tensor:
        """Speed (m/s) of the feet's stance stroke: stride / (duty / frequency)."""
        return self.stride * self.frequency / self.duty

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


def gait_table(
    gaits: Sequence[dict[str, float]] = GAIT_FAMILY,
    num_envs: int = 20,
    steps: int | None = None,
    seed: int = 0,
    **env_options,
) -> list[dict[str, float]]:
    """Roll each gait out in ``num_envs`` envs (one batched env per gait, seeds differ by env)
    and return per gait: its parameters, mean body-frame v_x, mean base height, mean world-frame
    x progress per second and the number of envs that fell."""
    rows = []
    for params in gaits:
        env = Solo12Env(num_envs=num_envs, device="cpu", seed=seed, **env_options)
        gait = TrotGait.for_env(env, **params)
        n = env.config.episode_length if steps is None else steps
        with torch.no_grad():
            ro = env.rollout(n, gait, break_when_any_done=False)
        nxt = ro["next"]
        fell = nxt["terminated"].any(dim=1).squeeze(-1)
        x = nxt["base_pos"][..., 0]
        rows.append(
            {
                "base_height": float(gait.base_height),
                "frequency": float(gait.frequency),
                "stride": float(gait.stride),
                "swing_height": float(gait.swing_height),
                "mean_vx": float(nxt["base_linvel"][..., 0].mean()),
                "mean_height": float(nxt["base_height"].mean()),
                "world_vx": float((x[:, -1] - x[:, 0]).mean() / ((n - 1) * env.config.control_dt)),
                "mean_reward": float(nxt["reward"].mean()),
                "falls": int(fell.sum()),
                "num_envs": num_envs,
            }
        )
        env.close()
    return rows


if __name__ == "__main__":  # python -m doi_torchrl.envs.gaits: the gait table
    import argparse

    parser = argparse.ArgumentParser(description="Measure the TrotGait family on Solo12Env.")
    parser.add_argument("--num-envs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    family = [dict(g) for g in GAIT_FAMILY]
    family += [
        {"base_height": 0.24, "frequency": 3.0, "stride": 0.19},
        {"base_height": 0.24, "frequency": 2.5, "stride": 0.22},
    ]
    print("base_height frequency stride swing | mean_vx world_vx mean_height reward | falls/envs")
    for r in gait_table(family, num_envs=args.num_envs, seed=args.seed):
        print(
            f"{r['base_height']:.2f} {r['frequency']:.1f} {r['stride']:.2f} "
            f"{r['swing_height']:.2f} | "
            f"{r['mean_vx']:.3f} {r['world_vx']:.3f} {r['mean_height']:.3f} "
            f"{r['mean_reward']:.3f} | {r['falls']}/{r['num_envs']}"
        )
