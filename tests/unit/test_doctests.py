"""The ``Examples:`` sections of the losses run as doctests (default test run)."""

import doctest
import importlib

import pytest

MODULES = [
    "doi_torchrl.objectives.doi",
    "doi_torchrl.objectives.kl_constraint",
    "doi_torchrl.objectives.skill_discriminator",
    "doi_torchrl.objectives.smodice",
    "doi_torchrl.objectives.state_discriminator",
    "doi_torchrl.objectives.weighted_bc",
]
LOSSES = [
    "DOILoss",
    "KLConstraintLoss",
    "SkillDiscriminatorLoss",
    "SMODICELoss",
    "StateDiscriminatorLoss",
    "WeightedBCLoss",
]


@pytest.mark.parametrize("name", MODULES)
def test_module_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, verbose=False)
    assert result.attempted > 0, f"{name} has no doctest"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


@pytest.mark.parametrize("name", LOSSES)
def test_every_loss_docstring_has_examples(name):
    import doi_torchrl.objectives as objectives

    doc = getattr(objectives, name).__doc__
    assert "Examples:" in doc and ">>> " in doc.split("Examples:", 1)[1]
