"""Headless rendering (EGL; Mesa's software renderer works without a GPU) and MP4 (or GIF)
videos of SOLO12 rollouts."""

from __future__ import annotations

import copy
import os
import pathlib
import platform
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from doi_torchrl.io import atomic_write

__all__ = ["render_rollout", "write_video"]


def ensure_gl() -> None:
    """Select EGL unless ``MUJOCO_GL`` is set (before MuJoCo's rendering is first imported)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def _gl_context_class():
    """The OpenGL context class: MuJoCo's choice, or EGL when that choice (GLFW) cannot work
    headless (MuJoCo picks its backend at import, possibly before :func:`ensure_gl` ran)."""
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    headless = platform.system() == "Linux" and not os.environ.get("DISPLAY")
    if headless and backend in ("", "egl", "glfw", "enable", "enabled", "on", "true", "1"):
        from mujoco.egl import GLContext

        return GLContext
    from mujoco.rendering.classic import gl_context

    return gl_context.GLContext


class OffscreenRenderer:
    """Minimal offscreen MuJoCo renderer (RGB frames from a named camera), headless-safe, with
    no multisampling (a SOLO12 frame in 12 ms instead of 29 ms with Mesa's software rasteriser;
    the model is not changed)."""

    def __init__(self, model: Any, width: int, height: int) -> None:
        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"render size {width}x{height} exceeds the offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.width, self.height = width, height
        self._ctx = _gl_context_class()(width, height)
        self._ctx.make_current()
        if model.vis.quality.offsamples != 0:
            model = copy.copy(model)  # the GL buffers are made from this copy only
            model.vis.quality.offsamples = 0
        self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._rect = mujoco.MjrRect(0, 0, width, height)

    def render(self, model: Any, data: Any, camera: str | int = "track") -> np.ndarray:
        """RGB frame ``[height, width, 3]`` uint8 of ``data`` (forwarded) seen by ``camera``."""
        import mujoco

        cam_id = model.camera(camera).id if isinstance(camera, str) else int(camera)
        if not 0 <= cam_id < model.ncam:
            raise ValueError(f"camera {camera!r} not in the model ({model.ncam} cameras)")
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._ctx.make_current()
        mujoco.mjv_updateScene(
            model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(pixels, None, self._rect, self._mjr)
        return np.flipud(pixels).copy()

    def close(self) -> None:
        if self._mjr is not None:
            self._mjr.free()
            self._mjr = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None


def write_video(
    frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: float = 50.0
) -> pathlib.Path:
    """Write RGB frames ``[T, H, W, 3]`` uint8 to ``path`` atomically; return the path written:
    ``.mp4`` is H.264 (imageio's ffmpeg), or a GIF of the same stem where ffmpeg is missing."""
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(
            f"write_video: frames must be a non-empty uint8 array [T, H, W, 3], got "
            f"{frames.dtype} {tuple(frames.shape)} (for {os.fspath(path)!r})"
        )
    path = pathlib.Path(path)

    def _atomic(target: pathlib.Path, **kwargs: Any) -> pathlib.Path:
        return atomic_write(target, lambda tmp: imageio.mimwrite(tmp, list(frames), **kwargs))

    if path.suffix.lower() == ".gif":
        return _atomic(path, duration=1.0 / fps, loop=0)
    try:
        return _atomic(path, fps=fps, codec="libx264", macro_block_size=8, format="FFMPEG")
    except Exception:  # noqa: BLE001 - ffmpeg missing or failing: GIF fallback
        return _atomic(path.with_suffix(".gif"), duration=1.0 / fps, loop=0)


def render_rollout(
    env: Any,
    policy: Any,
    paths: Sequence[str | os.PathLike] | None = None,
    *,
    max_steps: int | None = None,
    indices: Sequence[int] = (0,),
    width: int = 320,
    height: int = 240,
    every: int = 1,
) -> list[np.ndarray]:
    """Roll ``policy`` out in ``env`` (a batched :class:`~doi_torchrl.envs.Solo12Env`) from one
    reset for at most ``max_steps`` (default: the episode length), rendering each env of
    ``indices`` every ``every`` steps until its own episode ends; returns one frame array
    ``[T, H, W, 3]`` uint8 per index (one renderer serves them all). With ``paths`` (one per
    index), also writes them (:func:`write_video`, at the real-time frame rate)."""
    cfg = env.config
    max_steps = cfg.episode_length if max_steps is None else max_steps
    indices = [int(i) for i in indices]
    if paths is not None and len(paths) != len(indices):
        raise ValueError(f"render_rollout: {len(paths)} paths for {len(indices)} env indices")
    frames: list[list[np.ndarray]] = [[] for _ in indices]
    live = list(range(len(indices)))  # positions whose episode has not ended

    def snap() -> None:
        for k in live:
            frames[k].append(env.render(index=indices[k], width=width, height=height))

    with torch.no_grad():
        td = env.reset()
        snap()
        for t in range(max_steps):
            td = policy(td)
            td = env.step(td)
            if (t + 1) % every == 0:
                snap()
            done = td["next", "done"].reshape(-1)
            live = [k for k in live if not bool(done[indices[k]])]
            if not live:
                break
            td = step_mdp(td)
    out = [np.stack(f) for f in frames]
    if paths is not None:
        for video, path in zip(out, paths, strict=True):
            write_video(video, path, fps=1.0 / (cfg.control_dt * every))
    return out
