"""Every public class and function named in a ``doi_torchrl`` ``__all__`` has a docstring."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil
import warnings

import doi_torchrl


def _modules():
    yield doi_torchrl
    for info in pkgutil.walk_packages(doi_torchrl.__path__, "doi_torchrl."):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            yield importlib.import_module(info.name)


def _own_docstring(obj) -> bool:
    """A docstring written for ``obj`` itself: not inherited from a base class and not the
    signature ``dataclasses`` fills in."""
    doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else obj.__doc__
    if not doc or not doc.strip():
        return False
    return not (dataclasses.is_dataclass(obj) and doc.startswith(f"{obj.__name__}("))


def test_every_public_name_has_a_docstring():
    missing = []
    seen = set()
    for module in _modules():
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name, None)
            if obj is None:
                missing.append(f"{module.__name__}.{name} (in __all__ but not defined)")
                continue
            if not (inspect.isclass(obj) or inspect.isfunction(obj)) or id(obj) in seen:
                continue
            seen.add(id(obj))
            if not _own_docstring(obj):
                missing.append(f"{module.__name__}.{name}")
    assert not missing, "public names without a docstring:\n  " + "\n  ".join(sorted(missing))
