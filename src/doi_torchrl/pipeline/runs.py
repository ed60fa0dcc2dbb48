"""Run folders, devices and loggers of the SOLO12 recipes.

An ``out_dir`` holds one run, and one process at a time works in it. :func:`open_run_dir`:

1. refuses a non-empty folder with files the project did not write and no run in it (unless
   ``overwrite``), before anything is written there;
2. takes the folder's OS lock (:class:`doi_torchrl.io.DirLock`, the file ``out_dir/.lock``): a
   second run into a held folder fails at once naming the folder and the holder's pid, and the
   kernel releases the lock however the holder ends (a lock file left by a killed run is reused);
3. compares ``config.json``, the run's signature (the resolved config minus keys that do not
   change results), with the new one:

   * the same signature resumes (the DOI checkpoint, the saved policy);
   * another signature in a folder without progress (no checkpoint, no ``metrics.json``: the
     earlier run failed before its first checkpoint) is replaced, so a corrected rerun is never
     blocked by the failed attempt;
   * another signature with progress is refused unless ``overwrite``;
   * a ``config.json`` that cannot be read is refused naming the file unless ``overwrite``.

Replacing removes only what the project writes into a run folder (:data:`RUN_ENTRIES`); any
other file a user put there stays. The recipes validate their config before calling this, so an
invalid config never writes anything.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from doi_torchrl.device import resolve_device  # noqa: F401  (re-exported for the recipes)
from doi_torchrl.io import (
    DirLock,
    ReadBackError,
    atomic_write_json,
    read_json,
    remove_stale_staging,
)

__all__ = [
    "NON_RESULT_KEYS",
    "RUN_ENTRIES",
    "close_logger",
    "log_files",
    "make_logger",
    "open_run_dir",
    "prepare_out_dir",
    "resolve_device",
    "run_signature",
    "wandb_configured",
    "wandb_mode",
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

#: What a recipe writes into its run folder: the only entries ``overwrite`` may remove.
#: ``config.json`` comes last, so an interrupted removal still names the old config.
RUN_ENTRIES = (
    "metrics.json",
    "history.json",
    "checkpoints",
    "plots",
    "videos",
    "policies",
    "logs",
    "wandb",
    "config.json",
)
#: Entries whose presence means the run made progress worth keeping.
_PROGRESS = ("metrics.json", "checkpoints")


def run_signature(cfg: Any) -> dict:
    """The resolved config minus :data:`NON_RESULT_KEYS`: what ``config.json`` records."""
    from omegaconf import OmegaConf

    resolved = cfg if isinstance(cfg, dict) else OmegaConf.to_container(cfg, resolve=True)
    return {k: v for k, v in resolved.items() if k not in NON_RESULT_KEYS}


def _user_entries(out_dir: Path) -> list[str]:
    """Entries of ``out_dir`` the project did not write (its lock and staging files aside)."""
    names = {*RUN_ENTRIES, DirLock.FILE}
    staging = tuple(f".{n}" for n in RUN_ENTRIES)
    return sorted(
        e.name for e in out_dir.iterdir() if e.name not in names and not e.name.startswith(staging)
    )


def _has_progress(out_dir: Path) -> bool:
    checkpoints = out_dir / "checkpoints"
    return (out_dir / "metrics.json").exists() or (
        checkpoints.is_dir() and any(checkpoints.iterdir())
    )


def _clear_run(out_dir: Path) -> None:
    """Remove what the project wrote into ``out_dir``; any other entry stays."""
    for name in RUN_ENTRIES:
        path = out_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def open_run_dir(out_dir: Path, signature: dict, overwrite: bool) -> tuple[DirLock, bool]:
    """Lock ``out_dir`` for this run and write its ``config.json``: ``(held lock, resumed)``.

    The caller releases the lock when the run ends (``with lock:``); see the module docstring
    for the rule. Raises :class:`~doi_torchrl.io.LockedError` if another process holds it,
    :class:`FileExistsError` if it holds another run or a user's files.
    """
    out_dir = Path(out_dir)
    config_file = out_dir / "config.json"
    if out_dir.is_dir() and not config_file.exists() and not overwrite:
        user = _user_entries(out_dir)
        if user:  # checked before the lock, which would add a file to the user's folder
            raise FileExistsError(
                f"{out_dir} is not empty and holds no run (it has {user[:5]}); pass "
                "overwrite=true to run there anyway (only the run's own files are ever "
                "replaced) or choose another out_dir"
            )
    lock = DirLock(out_dir, what="run folder").acquire()
    try:
        resumed = _claim(out_dir, config_file, signature, overwrite)
    except BaseException:
        lock.release()
        raise
    return lock, resumed


def _claim(out_dir: Path, config_file: Path, signature: dict, overwrite: bool) -> bool:
    for name in RUN_ENTRIES:  # temporary files of atomic writes a killed run left behind
        remove_stale_staging(out_dir / name)
    if config_file.exists():
        try:
            previous = read_json(config_file, "run config")
        except ReadBackError as err:
            if not overwrite:
                raise ReadBackError(
                    f"{err}; pass overwrite=true to replace the run in {out_dir}"
                ) from err
            previous = None
        if previous == signature:
            print(f"resuming the run in {out_dir}")
            return True
        if previous is not None and not overwrite and _has_progress(out_dir):
            missing = object()  # a key present on one side only differs, whatever its value
            diff = sorted(
                k
                for k in set(previous) | set(signature)
                if not isinstance(previous, dict)
                or previous.get(k, missing) != signature.get(k, missing)
            )
            raise FileExistsError(
                f"{out_dir} holds a run of a different config (differs in {diff}); "
                "pass overwrite=true to replace it or choose another out_dir"
            )
        if previous is not None and not overwrite:
            print(
                f"replacing the unfinished run in {out_dir} (it failed before its first checkpoint)"
            )
        _clear_run(out_dir)
    elif overwrite:
        _clear_run(out_dir)
    atomic_write_json(signature, config_file)
    return False


def prepare_out_dir(out_dir: Path, signature: dict, overwrite: bool) -> bool:
    """:func:`open_run_dir` without keeping the lock: ``True`` if it resumes a run of the same
    config. For tools that set up a folder and exit; a running recipe keeps the lock."""
    lock, resumed = open_run_dir(out_dir, signature, overwrite)
    lock.release()
    return resumed


def wandb_mode() -> str:
    """The one W&B mode rule: ``WANDB_MODE`` if set (``run`` means online, ``dryrun`` offline),
    else ``"online"`` if the user set W&B up (``WANDB_API_KEY``, or a key stored by
    ``wandb login`` in ``~/.netrc``), else ``"offline"``."""
    mode = os.environ.get("WANDB_MODE")
    if mode:
        return {"run": "online", "dryrun": "offline"}.get(mode, mode)
    if os.environ.get("WANDB_API_KEY"):
        return "online"
    import netrc

    try:
        found = netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        found = False
    return "online" if found else "offline"


def wandb_configured() -> bool:
    """``True`` if :func:`wandb_mode` is online."""
    return wandb_mode() == "online"


def make_logger(cfg: Any, out_dir: Path, signature: dict):
    """TorchRL's CSV or W&B logger writing into ``out_dir`` (``None`` for ``logger=none``)."""
    if cfg.logger in (None, "none"):
        return None
    from torchrl.record.loggers import CSVLogger, WandbLogger

    name = out_dir.name
    if cfg.logger == "csv":
        return CSVLogger(exp_name=name, log_dir=str(out_dir / "logs"))
    return WandbLogger(
        exp_name=name,
        save_dir=str(out_dir),
        project=cfg.wandb_project,
        offline=wandb_mode() != "online",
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
