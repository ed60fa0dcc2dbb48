"""Run directories, devices and loggers of the SOLO12 recipes.

An ``out_dir`` holds one run: ``config.json`` is its signature (the resolved config minus keys
that do not change results). Re-running the same signature into it resumes; another signature
is refused unless ``overwrite``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from doi_torchrl.device import resolve_device  # noqa: F401  (re-exported for the recipes)
from doi_torchrl.io import atomic_write_json

__all__ = [
    "NON_RESULT_KEYS",
    "close_logger",
    "log_files",
    "make_logger",
    "prepare_out_dir",
    "resolve_device",
    "run_signature",
    "wandb_configured",
]

#: Config keys that do not change a run's results (everything else must match to resume).
NON_RESULT_KEYS = (
    "logger",
    "progress",
    "overwrite",
    "out_dir",
    "device",
    "num_threads",
    "wandb_project",
)


def run_signature(cfg: Any) -> dict:
    """The resolved config minus :data:`NON_RESULT_KEYS`: what ``config.json`` records."""
    from omegaconf import OmegaConf

    resolved = OmegaConf.to_container(cfg, resolve=True)
    return {k: v for k, v in resolved.items() if k not in NON_RESULT_KEYS}


def prepare_out_dir(out_dir: Path, signature: dict, overwrite: bool) -> bool:
    """Create ``out_dir`` with ``config.json``; ``True`` if it resumes a run of the same config."""
    config_file = out_dir / "config.json"
    if config_file.exists():
        previous = json.loads(config_file.read_text())
        if previous == signature:
            print(f"resuming the run in {out_dir}")
            return True
        if not overwrite:
            missing = object()  # a key present on one side only differs, whatever its value
            diff = sorted(
                k
                for k in set(previous) | set(signature)
                if previous.get(k, missing) != signature.get(k, missing)
            )
            raise FileExistsError(
                f"{out_dir} holds a run of a different config (differs in {diff}); "
                "pass overwrite=true to replace it or choose another out_dir"
            )
        shutil.rmtree(out_dir)
    elif out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} is not empty and holds no run; pass overwrite=true")
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(signature, config_file)
    return False


def wandb_configured() -> bool:
    """W&B runs online only if the user set it up: ``WANDB_MODE`` (honoured as given), an API
    key in the environment or stored by ``wandb login`` (``~/.netrc``). Otherwise offline."""
    mode = os.environ.get("WANDB_MODE")
    if mode:
        return mode in ("online", "run")
    if os.environ.get("WANDB_API_KEY"):
        return True
    import netrc

    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def make_logger(cfg: Any, out_dir: Path, signature: dict):
    """The run's TorchRL logger for ``cfg.logger`` (``none`` → ``None``, ``csv``, ``wandb``)."""
    if cfg.logger in (None, "none"):
        return None
    from torchrl.record.loggers import CSVLogger, WandbLogger

    name = out_dir.name
    if cfg.logger == "csv":
        return CSVLogger(exp_name=name, log_dir=str(out_dir / "logs"))
    mode = "online" if wandb_configured() else "offline"
    return WandbLogger(
        exp_name=name,
        save_dir=str(out_dir),
        project=cfg.wandb_project,
        offline=mode == "offline",
        config=signature,
    )


def close_logger(logger: Any) -> None:
    """Finish a W&B run (so every job of a Hydra multirun or sweep gets its own, complete run)."""
    from torchrl.record.loggers import WandbLogger

    if isinstance(logger, WandbLogger):
        logger.experiment.finish()


def log_files(logger, images: dict[str, Path], videos: dict[str, Path]) -> None:
    """Plots and videos to W&B (the CSV logger keeps them as files in out_dir)."""
    from torchrl.record.loggers import WandbLogger

    if isinstance(logger, WandbLogger):
        import wandb

        logger.experiment.log({k: wandb.Image(str(v)) for k, v in images.items()})
        logger.experiment.log(
            {k: wandb.Video(str(v), format=v.suffix[1:]) for k, v in videos.items()}
        )
