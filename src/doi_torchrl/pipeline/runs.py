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

import netrc
import os
import shutil
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from torchrl.record.loggers import CSVLogger, WandbLogger

from doi_torchrl.config import NON_RESULT_KEYS
from doi_torchrl.data import DatasetError
from doi_torchrl.data.stamp import dataset_root, dataset_stamp, stamp_changes
from doi_torchrl.device import resolve_device  # noqa: F401  (re-exported for the recipes)
from doi_torchrl.io import (
    DirLock,
    ReadBackError,
    atomic_write_json,
    read_json,
    remove_stale_staging_tree,
)
from doi_torchrl.metrics import RunMetrics

__all__ = [
    "DATASETS_FILE",
    "NON_RESULT_KEYS",
    "RUN_ENTRIES",
    "check_datasets",
    "close_logger",
    "finished_metrics",
    "log_files",
    "make_logger",
    "open_run_dir",
    "prepare_out_dir",
    "resolve_device",
    "run_signature",
    "wandb_configured",
    "wandb_mode",
]


#: The content stamps of the datasets a run read (:func:`check_datasets`).
DATASETS_FILE = "datasets.json"

#: What a recipe writes into its run folder: the only entries ``overwrite`` may remove.
#: ``config.json`` comes last, so an interrupted removal still names the old config.
RUN_ENTRIES = (
    "metrics.json",
    DATASETS_FILE,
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
    """Record what the run reads, or refuse a resumed run whose data changed; returns whether
    the run still resumes.

    ``datasets``: ``{role: reference}``, e.g. ``{"D_E": "<Minari id>", "D_O": Path(...)}``
    (:func:`doi_torchrl.data.stamp.dataset_stamp` reads each). A new run, or a resumed one
    without progress, writes the stamps into ``out_dir/datasets.json``. A resumed run with
    progress compares them with the recorded ones: a dataset that is another one or whose files
    changed raises :class:`~doi_torchrl.data.DatasetError` naming it and what changed, before
    anything trained on the old data is reused; with ``overwrite`` the run's files are replaced
    instead (``config.json`` rewritten from ``signature``) and the run starts afresh.
    """
    out_dir = Path(out_dir)
    file = out_dir / DATASETS_FILE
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
    """The ``metrics.json`` of a finished run in ``out_dir`` (``None`` if it is not finished):
    a rerun of the same config returns it and leaves the run's files as they are. A run written
    with ``evaluate=false`` is not finished for a rerun that evaluates."""
    file = Path(out_dir) / "metrics.json"
    if not file.exists():
        return None
    metrics = RunMetrics.read(file).to_dict()
    if evaluate and metrics.get("return_pct_expert") is None:
        return None
    return metrics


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
