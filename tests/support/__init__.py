"""What the tests share besides fixtures (``tests/conftest.py``): exact tabular references,
dataset builders, read-only views and the recipes' test helpers. ``tests/`` is on the test
session's path (``pythonpath`` in ``pyproject.toml``): ``from support.tabular import ...``."""
