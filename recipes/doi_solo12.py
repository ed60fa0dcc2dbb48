"""Diverse Offline Imitation on the SOLO12 quadruped, end to end: ``recipes/doi.py`` with
``task=solo12`` (the same code), with this recipe's own default folders
(``outputs/doi_solo12/<preset>/...``, ``multirun/doi_solo12/...``) and run signature, so its
run folders resume as before.

    python recipes/doi_solo12.py                                 # quick preset (CPU minutes)
    python recipes/doi_solo12.py preset=tiny epsilon=2 logger=none
    python recipes/doi_solo12.py -m epsilon=0,1,2,4 seed=0,1     # Hydra multirun

The stages and the configuration are described in ``recipes/doi.py``; the config is
``recipes/config/doi/doi_solo12.yaml`` (presets in ``recipes/config/doi/preset/``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

_spec = importlib.util.spec_from_file_location("doi_recipe", Path(__file__).with_name("doi.py"))
doi = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(doi)

run = doi.run
default_out_dir = doi.default_out_dir
validate_config = doi.validate_config
note_multirun = doi.note_multirun


@hydra.main(config_path="config/doi", config_name="doi_solo12", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = run(cfg)
    return metrics["return_pct_expert"]


if __name__ == "__main__":
    note_multirun(sys.argv[1:])  # names a sweep's folders from its overrides
    main()
