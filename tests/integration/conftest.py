"""Fixtures of the integration tier: the session's tiny SOLO12 datasets and the main recipe
imported as a module."""

from __future__ import annotations

from pathlib import Path

import pytest

from support.recipes import load_recipe, tiny_data_dir


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    """The tiny datasets (seed 0), collected once per session (:func:`tiny_data_dir`)."""
    return tiny_data_dir(tmp_path_factory)


@pytest.fixture(scope="module")
def recipe():
    """``recipes/doi.py`` (which ``recipes/doi_solo12.py`` links to), imported as a module; runs
    compose its config ``doi``."""
    return load_recipe()
