"""Collect the SOLO12 offline datasets (expert D_E and offline D_O) with a dataset card each.

    python recipes/collect_solo12.py                       # preset=quick, CPU, a few minutes
    python recipes/collect_solo12.py preset=tiny out_dir=/tmp/solo12 overwrite=true
    python recipes/collect_solo12.py preset=paper seed=1   # 1M transitions each

Writes ``out_dir/expert`` and ``out_dir/offline`` (:class:`doi_torchrl.data.OfflineDataset`
directories with ``metadata.json``), ``expert.png`` / ``offline.png`` and ``collection.json``,
and prints a per-source table. Configuration: ``recipes/config/collect_solo12.yaml``.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
from omegaconf import DictConfig, OmegaConf

from doi_torchrl.collect import collect_datasets
from doi_torchrl.io import DirLock
from doi_torchrl.progress import setup_console

setup_console()  # in a log file: one line per warning (before @hydra.main, which may warn)


@hydra.main(config_path="config", config_name="collect_solo12", version_base="1.3")
def main(cfg: DictConfig) -> None:
    overrides = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(overrides, dict)
    collection = {
        key: overrides[key]
        for key in (
            "composition",
            "env_options",
            "num_threads",
            "expert_transitions",
            "offline_transitions",
            "num_envs",
        )
    }
    start = time.perf_counter()
    # the data-cache lock the DOI recipes take (collect.ensure_datasets): a recipe that finds
    # this folder being collected waits for it, and this waits for a running collection
    with DirLock(cfg.out_dir, what="data cache").acquire(wait=True):
        expert, offline = collect_datasets(
            cfg.out_dir,
            preset=cfg.preset,
            seed=int(cfg.seed),
            overwrite=bool(cfg.overwrite),
            progress=bool(cfg.progress),
            config=collection,
            device=cfg.device,
            plots=bool(cfg.plots),
        )
    print(f"expert:  {expert}\noffline: {offline}\ntotal {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
