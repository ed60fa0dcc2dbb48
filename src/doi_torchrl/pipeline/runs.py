"""Run folders, devices and loggers of the recipes.

:func:`open_run_dir` refuses a non-empty folder holding no run unless ``overwrite``, takes the
folder's OS lock (:class:`doi_torchrl.io.DirLock`: a second run fails at once naming the holder's
pid) and compares ``config.json`` (the recipe's run signature: its resolved config minus the
keys that leave results alone) with the new one: the same resumes; another replaces a run
without progress (no checkpoint, no ``metrics.json``) and is refused otherwise unless
``overwrite``, as is an unreadable ``config.json``. Replacing removes only what the project
writes (:data:`_RUN_ENTRIES`); a user's other files stay.
"""

from __future__ import annotations

import netrc
import os
import shutil
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, WandbLogger

from doi_torchrl.config import RunConfig
from doi_torchrl.data import DatasetError
from doi_torchrl.data.stamp import dataset_root, dataset_stamp, stamp_changes
from doi_torchrl.device import flush_denormals, resolve_device  # noqa: F401  (for the recipes)
from doi_torchrl.io import (
    DirLock,
    ReadBackError,
    atomic_write_json,
    read_json,
    remove_stale_staging_tree,
)
from doi_torchrl.metrics import RunMetrics

__all__ = [
    "check_datasets",
    "close_logger",
    "finished_metrics",
    "log_files",
    "make_logger",
    "open_run_dir",
    "resolve_device",
    "wandb_configured",
]

_DATASETS_FILE = "datasets.json"  # the content stamps of the datasets a run read

#: What a recipe writes into its run folder: the only entries ``overwrite`` may remove
#: (``config.json`` last, so an interrupted removal still names the old config).
_RUN_ENTRIES = (
    "metrics.json",
    _DATASETS_FILE,
    "history.json",
    "checkpoints",
    "plots",
    "videos",
    "policies",
    "logs",
    "wandb",
    "config.json",
)


def _user_entries(out_dir: Path) -> list[str]:
    names = {*_RUN_ENTRIES, DirLock.FILE}
    staging = tuple(f".{n}" for n in _RUN_ENTRIES)
    return sorted(
        e.name for e in out_dir.iterdir() if e.name not in names and not e.name.startswith(staging)
    )


def _has_progress(out_dir: Path) -> bool:
    checkpoints = out_dir / "checkpoints"
    return (out_dir / "metrics.json").exists() or (
        checkpoints.is_dir() and any(checkpoints.iterdir())
    )


def _clear_run(out_dir: Path) -> None:
    for name in _RUN_ENTRIES:
        path = out_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def open_run_dir(out_dir: Path, signature: dict, overwrite: bool) -> tuple[DirLock, bool]:
    """Lock ``out_dir`` (the caller releases it) and write its ``config.json``; returns
    ``(lock, resumed)``. Raises :class:`~doi_torchrl.io.LockedError` if another process holds
    it, :class:`FileExistsError` if it holds another run or a user's files."""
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
    remove_stale_staging_tree(out_dir)  # staging files a killed run left, in every subfolder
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


def check_datasets(
    out_dir: Path,
    datasets: dict[str, Any],
    resumed: bool,
    *,
    overwrite: bool = False,
    signature: dict | None = None,
) -> bool:
    """Write the stamps of ``datasets`` (``{role: reference}``) into ``out_dir/datasets.json``,
    or, for a resumed run with progress, compare them with the recorded ones: a changed dataset
    raises :class:`~doi_torchrl.data.DatasetError` naming it and what changed, unless
    ``overwrite`` (the run is then replaced, ``config.json`` from ``signature``). Returns whether
    the run still resumes."""
    out_dir = Path(out_dir)
    file = out_dir / _DATASETS_FILE
    now = {
        role: {"ref": str(ref), "path": str(dataset_root(ref)), "stamp": dataset_stamp(ref)}
        for role, ref in datasets.items()
        if ref is not None
    }
    if resumed and file.exists() and _has_progress(out_dir):
        before = read_json(file, "dataset stamps")
        for role, entry in now.items():
            old = before.get(role) if isinstance(before, dict) else None
            if old is None or old.get("stamp") == entry["stamp"]:
                continue
            changes = stamp_changes(old.get("stamp", {}), entry["stamp"])
            if old.get("path") != entry["path"]:
                changes.insert(0, f"was {old.get('path')}")
            what = f"{role} changed since the run in {out_dir} was trained on it"
            detail = "; ".join(changes) or "another dataset"
            if overwrite and signature is not None:
                print(f"{what} ({detail}): replacing the run (overwrite=true)")
                _clear_run(out_dir)
                atomic_write_json(signature, out_dir / "config.json")
                atomic_write_json(now, file)
                return False
            raise DatasetError(
                f"{what} ({detail}): the run's checkpoints and metrics belong to the old data. "
                "Pass overwrite=true to train again on the data as it is now, restore the old "
                "data, or choose another out_dir",
                path=f"{entry['ref']} ({entry['path']})",
            )
        return resumed
    atomic_write_json(now, file)
    return resumed


def finished_metrics(out_dir: Path, evaluate: bool = True) -> dict | None:
    """The ``metrics.json`` of a finished run in ``out_dir``, else ``None`` (a run without
    evaluation is not finished for one that evaluates)."""
    file = Path(out_dir) / "metrics.json"
    if not file.exists():
        return None
    metrics = RunMetrics.read(file).to_dict()
    if evaluate and metrics.get("return_pct_expert") is None:
        return None
    return metrics


def wandb_configured() -> bool:
    """Whether W&B runs online: ``WANDB_MODE`` if set (``online`` or ``run``), else whether the
    user set W&B up (``WANDB_API_KEY``, or a key stored by ``wandb login`` in ``~/.netrc``)."""
    mode = os.environ.get("WANDB_MODE")
    if mode:
        return mode in ("online", "run")
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def make_logger(run: RunConfig, out_dir: Path, signature: dict):
    """``run.logger``: TorchRL's CSV or W&B logger writing into ``out_dir`` (``None``: none)."""
    if run.logger in (None, "none"):
        return None
    name = out_dir.name
    if run.logger == "csv":
        return CSVLogger(exp_name=name, log_dir=str(out_dir / "logs"))
    return WandbLogger(
        exp_name=name,
        save_dir=str(out_dir),
        project=run.wandb_project,
        offline=not wandb_configured(),
        config=signature,
    )


def close_logger(logger: Any) -> None:
    """Finish a W&B run (every job of a multirun gets its own)."""
    if isinstance(logger, WandbLogger):
        logger.experiment.finish()


def log_files(logger, images: dict[str, Path], videos: dict[str, Path]) -> None:
    """Plots and videos to W&B (the CSV logger keeps them as files in out_dir)."""
    if isinstance(logger, WandbLogger):
        import wandb

        logger.experiment.log({k: wandb.Image(str(v)) for k, v in images.items()})
        logger.experiment.log(
            {k: wandb.Video(str(v), format=v.suffix[1:]) for k, v in videos.items()}
        )
