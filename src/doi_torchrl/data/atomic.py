"""Atomic directory replacement for datasets and collections (see :mod:`doi_torchrl.io`)."""

from doi_torchrl.io import remove_stale_staging, replace_dir, staging_dir

__all__ = ["remove_stale_staging", "replace_dir", "staging_dir"]
