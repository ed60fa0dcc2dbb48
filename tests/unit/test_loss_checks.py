"""Every loss: non-finite batches and bad hyper-parameters are refused with the name; the skip
switch skips; ε beyond log(batch) warns; key conventions (set_keys, cached in/out keys)."""

from __future__ import annotations

import math
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor

from doi_torchrl.objectives import (
    DOILoss,
    KLConstraintLoss,
    SkillDiscriminatorLoss,
    SMODICELoss,
    StateDiscriminatorLoss,
    WeightedBCLoss,
)

B, D, Z = 32, 4, 3


def _lin(i, o, ins, outs):
    return TensorDictModule(nn.Linear(i, o), ins, outs)


def _gaussian_actor():
    net = nn.Sequential(nn.Linear(D, 2), nn.Identity())

    class LocScale(nn.Module):
        def forward(self, x):
            loc = net(x)
            return loc, torch.ones_like(loc)

    return ProbabilisticActor(
        TensorDictModule(LocScale(), ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
    )


def _transitions(g: torch.Generator, b: int = B) -> dict:
    return {
        "observation": torch.randn(b, D, generator=g),
        "next": {
            "observation": torch.randn(b, D, generator=g),
            "terminated": torch.zeros(b, 1, dtype=torch.bool),
            "reward": torch.randn(b, 1, generator=g),
        },
        "initial": {"observation": torch.randn(b, D, generator=g)},
    }


def make_doi(**kwargs):
    torch.manual_seed(0)
    kwargs.setdefault("epsilon", 0.5)
    value = _lin(D, Z, ["observation"], ["state_value"])
    disc = _lin(D, Z, ["observation"], ["logits"])
    return DOILoss(value, None, disc, num_skills=Z, **kwargs)


def doi_batch(b: int = B):
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {**_transitions(g, b), "expert_log_weight": torch.randn(b, 1, generator=g)}, [b]
    )


def make_smodice(**kwargs):
    torch.manual_seed(0)
    return SMODICELoss(_lin(D, 1, ["observation"], ["state_value"]), gamma=0.9, **kwargs)


def smodice_batch():
    return TensorDict(_transitions(torch.Generator().manual_seed(2)), [B])


def make_state_disc(**kwargs):
    torch.manual_seed(0)
    return StateDiscriminatorLoss(_lin(D, 1, ["observation"], ["logit"]), **kwargs)


def state_disc_batch():
    g = torch.Generator().manual_seed(3)
    return TensorDict(
        {
            "expert": {"observation": torch.randn(B, D, generator=g)},
            "offline": {"observation": torch.randn(B, D, generator=g)},
        },
        [B],
    )


def make_bc(**kwargs):
    torch.manual_seed(0)
    return WeightedBCLoss(_gaussian_actor(), **kwargs)


def bc_batch():
    g = torch.Generator().manual_seed(4)
    return TensorDict(
        {
            "observation": torch.randn(B, D, generator=g),
            "action": torch.randn(B, 2, generator=g),
            "weight": torch.rand(B, 1, generator=g),
        },
        [B],
    )


def make_skill_disc(**kwargs):
    torch.manual_seed(0)
    return SkillDiscriminatorLoss(_lin(D, Z, ["observation"], ["logits"]), num_skills=Z, **kwargs)


def skill_disc_batch():
    g = torch.Generator().manual_seed(5)
    return TensorDict(
        {"observation": torch.randn(B, D, generator=g), "skill_weights": torch.rand(B, Z)}, [B]
    )


def make_kl(**kwargs):
    return KLConstraintLoss(Z, 0.5, **kwargs)


def kl_batch():
    return TensorDict({"kl_estimate": torch.rand(Z)}, [])


# (name, constructor, batch, key to spoil, rows of that key)
CASES = [
    ("DOILoss", make_doi, doi_batch, ("next", "observation"), B),
    ("DOILoss", make_doi, doi_batch, ("initial", "observation"), B),
    ("DOILoss", make_doi, doi_batch, "expert_log_weight", B),
    ("SMODICELoss", make_smodice, smodice_batch, ("next", "reward"), B),
    ("SMODICELoss", make_smodice, smodice_batch, "observation", B),
    ("StateDiscriminatorLoss", make_state_disc, state_disc_batch, ("expert", "observation"), B),
    ("WeightedBCLoss", make_bc, bc_batch, "weight", B),
    ("WeightedBCLoss", make_bc, bc_batch, "action", B),
    ("SkillDiscriminatorLoss", make_skill_disc, skill_disc_batch, "skill_weights", B),
    ("KLConstraintLoss", make_kl, kl_batch, "kl_estimate", Z),
]
IDS = [f"{c[0]}-{c[3]}" for c in CASES]


def _spoil(td: TensorDict, key, rows: list[int], value: float) -> TensorDict:
    td = td.clone()
    x = td.get(key)
    for r in rows:
        x[r] = value
    return td


@pytest.mark.parametrize("name, make, batch, key, total", CASES, ids=IDS)
def test_non_finite_batch_key_is_refused_with_key_and_count(name, make, batch, key, total):
    loss = make()
    loss(batch())  # clean batches pass
    bad = _spoil(batch(), key, [0, 2], math.nan)
    message = f"{name}: batch key {key!r} has 2 non-finite rows of {total} (NaN"
    with pytest.raises(ValueError, match=re.escape(message)):
        loss(bad)
    with pytest.raises(ValueError, match=re.escape(f"{key!r} has 1 non-finite rows")):
        loss(_spoil(batch(), key, [1], math.inf))


@pytest.mark.parametrize("name, make, batch, key, total", CASES, ids=IDS)
def test_check_finite_false_skips_the_check(name, make, batch, key, total):
    bad = _spoil(batch(), key, [0], math.nan)
    out = make(check_finite=False)(bad)  # no refusal: NaN flows through, as the user chose
    assert any(not torch.isfinite(v).all() for v in out.values())
    loss = make()
    loss.check_finite = False  # the attribute switches it too
    loss(bad)
    loss.check_finite = True
    with pytest.raises(ValueError, match="non-finite"):
        loss(bad)


def test_doi_message_is_exact_and_names_nested_key():
    bad = _spoil(doi_batch(), ("next", "observation"), [3, 4, 5], math.nan)
    with pytest.raises(ValueError) as err:
        make_doi()(bad)
    assert str(err.value) == (
        "DOILoss: batch key ('next', 'observation') has 3 non-finite rows of 32 (NaN/inf)"
    )


def test_doi_allows_minus_inf_log_expert_weight_but_not_plus_inf():
    loss = make_doi()
    out = loss(_spoil(doi_batch(), "expert_log_weight", [0, 1], -math.inf))  # weight 0: floored
    assert all(torch.isfinite(v).all() for v in out.values())
    with pytest.raises(ValueError, match=r"'expert_log_weight' has 1 non-finite rows .*\+inf"):
        loss(_spoil(doi_batch(), "expert_log_weight", [0], math.inf))


def test_weights_helpers_check_too():
    bad = _spoil(doi_batch(), ("next", "observation"), [0], math.nan).exclude("initial")
    loss = make_doi()
    for fn in (loss.log_weights, loss.skill_weights, loss.kl_estimates):
        with pytest.raises(ValueError, match="non-finite rows"):
            fn(bad)
    sm = make_smodice()
    bad = _spoil(smodice_batch(), ("next", "reward"), [0], math.nan).exclude("initial")
    for fn in (sm.log_weights, sm.importance_weights):
        with pytest.raises(ValueError, match=re.escape("('next', 'reward') has 1")):
            fn(bad)


@pytest.mark.parametrize(
    "make, kwargs, match",
    [
        (
            make_doi,
            {"epsilon": math.nan},
            "KLConstraintLoss: epsilon must be finite, got [nan, nan, nan]",
        ),
        (make_doi, {"epsilon": -0.1}, "KLConstraintLoss: epsilon must lie >= 0"),
        (
            make_doi,
            {"fixed_multiplier": math.nan},
            "KLConstraintLoss: fixed_multiplier must be finite, got [nan, nan, nan]",
        ),
        (
            make_doi,
            {"fixed_multiplier": 1.5},
            "KLConstraintLoss: fixed_multiplier must lie in [0, 1]",
        ),
        (
            make_doi,
            {"diversity_scale": math.inf},
            "DOILoss: diversity_scale must be a finite number in [0, inf), got inf",
        ),
        (make_doi, {"diversity_scale": -1.0}, "DOILoss: diversity_scale must be"),
        (make_doi, {"gamma": 1.0}, "DOILoss: gamma must be a finite number in [0, 1), got 1.0"),
        (make_doi, {"gamma": math.nan}, "DOILoss: gamma must be a finite number in [0, 1)"),
        (make_doi, {"ensemble_size": 0}, "DOILoss: ensemble_size must be an integer >= 1, got 0"),
        (make_doi, {"info_gain_coef": math.inf}, "DOILoss: info_gain_coef must be a finite"),
        (make_doi, {"log_q_floor": math.nan}, "DOILoss: log_q_floor must be a finite"),
        (make_smodice, {}, None),
        (
            lambda **kw: SMODICELoss(_lin(D, 1, ["observation"], ["state_value"]), gamma=1.0),
            {},
            "SMODICELoss: gamma must be a finite number in [0, 1), got 1.0",
        ),
        (
            lambda **kw: SMODICELoss(_lin(D, 1, ["observation"], ["state_value"]), gamma="abc"),
            {},
            "SMODICELoss: gamma must be a finite number in [0, 1), got 'abc'",
        ),
        (make_state_disc, {"gradient_penalty": -1.0}, "gradient_penalty must be a finite"),
        (make_state_disc, {"gradient_penalty": math.nan}, "gradient_penalty must be a finite"),
        (make_skill_disc, {"ensemble_size": 0}, "ensemble_size must be an integer >= 1"),
        (
            lambda **kw: KLConstraintLoss(0, 0.5),
            {},
            "KLConstraintLoss: num_skills must be an integer >= 1, got 0",
        ),
        (lambda **kw: KLConstraintLoss(True, 0.5), {}, "num_skills must be an integer >= 1"),
        (lambda **kw: KLConstraintLoss(2.5, 0.5), {}, "num_skills must be an integer >= 1"),
        (lambda **kw: KLConstraintLoss(3, math.inf), {}, "epsilon must be finite"),
    ],
)
def test_bad_hyper_parameters_are_refused_in_the_constructor(make, kwargs, match):
    if match is None:  # a valid construction, for contrast
        make(**kwargs)
        return
    with pytest.raises(ValueError, match=re.escape(match)):
        make(**kwargs)


def test_doi_num_skills_is_refused_with_the_argument():
    value = _lin(D, Z, ["observation"], ["state_value"])
    disc = _lin(D, Z, ["observation"], ["logits"])
    for bad in (0, True, 1.5):
        with pytest.raises(
            ValueError, match=re.escape(f"num_skills must be an integer >= 1, got {bad!r}")
        ):
            DOILoss(value, None, disc, num_skills=bad, epsilon=0.5)


def test_epsilon_beyond_log_batch_warns_once():
    loss = make_doi(epsilon=5.0)  # log 32 ≈ 3.466
    with pytest.warns(
        UserWarning, match=re.escape("epsilon=5 exceeds log(batch size)=log(32)=3.466")
    ):
        loss(doi_batch())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss(doi_batch())  # once only
        make_doi(epsilon=3.0)(doi_batch())  # within log 32
        make_doi(epsilon=5.0, fixed_multiplier=0.5)(doi_batch())  # ε unused with a fixed λ


def test_per_skill_epsilon_warning_uses_the_largest():
    loss = make_doi(epsilon=[0.1, 0.2, 4.0])
    with pytest.warns(UserWarning, match=re.escape("epsilon=4 exceeds log(batch size)=log(16)")):
        loss(doi_batch(16))


ALL = [make_doi, make_smodice, make_state_disc, make_bc, make_skill_disc, make_kl]


@pytest.mark.parametrize("make", ALL, ids=lambda m: m.__name__)
def test_in_and_out_keys_setters_store(make):
    loss = make()
    assert loss.in_keys and loss.out_keys
    loss.in_keys = ["a", ("b", "c")]
    loss.out_keys = ["loss_x"]
    assert loss.in_keys == ["a", ("b", "c")] and loss.out_keys == ["loss_x"]


def test_set_keys_refreshes_cached_in_keys():
    doi = make_doi()
    assert ("next", "terminated") in doi.in_keys  # cached now
    doi.set_keys(terminated="done", expert_log_weight="log_eta_e")
    assert ("next", "done") in doi.in_keys and "log_eta_e" in doi.in_keys
    assert ("next", "terminated") not in doi.in_keys
    td = doi_batch()
    td.rename_key_(("next", "terminated"), ("next", "done"))
    td.rename_key_("expert_log_weight", "log_eta_e")
    assert torch.isfinite(doi(td)["loss_value"])
    # the finite check follows the remapped key
    with pytest.raises(ValueError, match="'log_eta_e' has 1 non-finite"):
        doi(_spoil(td, "log_eta_e", [0], math.nan))

    kl = make_kl()
    assert kl.in_keys == ["kl_estimate"]
    kl.set_keys(kl_estimate="phi")
    assert kl.in_keys == ["phi"]

    sm = make_smodice()
    assert ("next", "reward") in sm.in_keys
    sm.set_keys(reward="r_e")
    assert ("next", "r_e") in sm.in_keys and ("next", "reward") not in sm.in_keys

    sd = make_skill_disc()
    sd.set_keys(skill_weights="eta")
    assert sd.in_keys == ["observation", "eta"]

    st = make_state_disc()
    st.set_keys(expert="demo")
    assert ("demo", "observation") in st.in_keys


def test_forward_dispatches_keyword_tensors():
    kl = make_kl()
    loss, lam, violation = kl(kl_estimate=torch.tensor([0.1, 0.5, 2.0]))
    assert lam.shape == (Z,) and torch.isfinite(loss)
    td = bc_batch()
    out = make_bc()(**{k: td[k] for k in ("observation", "action", "weight")})
    assert len(out) == 3 and torch.isfinite(out[0])
