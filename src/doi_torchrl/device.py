"""The one device rule: ``"auto"`` (or ``None``) means CUDA when present, else the CPU; and the
CPU's arithmetic every recipe sets first (:func:`flush_denormals`)."""

from __future__ import annotations

import torch

__all__ = ["flush_denormals", "numerics_signature", "resolve_device"]

_flushed = False  # whether flush_denormals turned flush-to-zero on (in numerics_signature)


def flush_denormals() -> bool:
    """Have the CPU treat subnormal floats as zero (flush-to-zero and denormals-are-zero:
    ``torch.set_flush_denormal``, x86 with SSE3); returns whether it could. Weights of unused
    units and Adam's moments of zero gradients decay into the subnormal range, where x86
    arithmetic is many times slower: after 35k SMODICE steps of the paper preset, its value
    network's forward (256-256, 3072 rows, one thread) took 134 ms with them, 5 ms flushed."""
    global _flushed
    _flushed = bool(torch.set_flush_denormal(True))
    return _flushed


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
    ``"cpu:<threads>:<capability>:torch<version>[:ftz]"`` (the thread count may split
    reductions, the vector capability orders sums, ``ftz``: :func:`flush_denormals`) or
    ``"cuda:<device name>:torch<version>"``."""
    device = resolve_device(device)
    if device.type == "cpu":
        capability = torch.backends.cpu.get_cpu_capability()
        ftz = ":ftz" if _flushed else ""
        return f"cpu:{torch.get_num_threads()}:{capability}:torch{torch.__version__}{ftz}"
    return f"{device.type}:{torch.cuda.get_device_name(device)}:torch{torch.__version__}"
