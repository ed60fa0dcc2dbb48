"""The one device rule: ``"auto"`` (or ``None``) means CUDA when present, else the CPU."""

from __future__ import annotations

import torch

__all__ = ["resolve_device"]


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """``"auto"``/``None`` → ``cuda`` if available else ``cpu``; otherwise ``torch.device(name)``,
    refusing CUDA on a machine without it."""
    if name is None or (isinstance(name, str) and name == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device: {name!r} is not a device (auto | cpu | cuda | cuda:N)") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available on this machine")
    return device


def numerics_signature(device: str | torch.device | None = "auto") -> str:
    """What floating-point results depend on besides inputs and seeds, for a cache key:
    ``"cpu:<threads>:<capability>:torch<version>"`` (the thread count may split reductions,
    the vector capability orders sums) or ``"cuda:<device name>:torch<version>"``."""
    device = resolve_device(device)
    if device.type == "cpu":
        capability = torch.backends.cpu.get_cpu_capability()
        return f"cpu:{torch.get_num_threads()}:{capability}:torch{torch.__version__}"
    return f"{device.type}:{torch.cuda.get_device_name(device)}:torch{torch.__version__}"
