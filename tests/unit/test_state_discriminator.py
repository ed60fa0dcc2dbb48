"""StateDiscriminatorLoss: Bayes-optimal logit = log density ratio; the gradient penalty term."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from doi_torchrl.objectives import StateDiscriminatorLoss


def _gaussian_batch(b, mu_e, mu_o, gen):
    d = mu_e.shape[0]
    return TensorDict(
        {
            "expert": {"x": mu_e + torch.randn(b, d, generator=gen)},
            "offline": {"x": mu_o + torch.randn(b, d, generator=gen)},
        },
        batch_size=[b],
    )


def _fit(gradient_penalty, steps=600):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    net = nn.Sequential(nn.Linear(2, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, 1))
    disc = TensorDictModule(net, in_keys=["x"], out_keys=["logit"])
    loss = StateDiscriminatorLoss(disc, gradient_penalty=gradient_penalty, generator=gen)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    mu_e, mu_o = torch.tensor([0.75, -0.5]), torch.tensor([-0.25, 0.0])
    for _ in range(steps):
        out = loss(_gaussian_batch(256, mu_e, mu_o, gen))
        opt.zero_grad()
        out["loss_discriminator"].backward()
        opt.step()
    return loss, mu_e, mu_o, out


def _analytic_log_ratio(x, mu_e, mu_o):
    # log N(x; μ_E, I) − log N(x; μ_O, I) = (μ_E − μ_O)·x − (|μ_E|² − |μ_O|²)/2: linear in x.
    return x @ (mu_e - mu_o) - 0.5 * (mu_e.pow(2).sum() - mu_o.pow(2).sum())


def _grid():
    g = torch.linspace(-1.5, 1.5, 13)
    return torch.cartesian_prod(g, g)


def test_without_penalty_logit_recovers_log_density_ratio():
    loss, mu_e, mu_o, out = _fit(gradient_penalty=0.0)
    x = _grid()
    pred = loss.log_ratio(TensorDict({"x": x}, [x.shape[0]])).squeeze(-1)
    true = _analytic_log_ratio(x, mu_e, mu_o)
    rmse = (pred - true).pow(2).mean().sqrt().item()
    corr = torch.corrcoef(torch.stack([pred, true]))[0, 1].item()
    assert rmse < 0.15, rmse
    assert corr > 0.99, corr
    assert out["gradient_penalty"].item() == 0.0
    assert 0.6 < out["accuracy"].item() < 0.85  # overlapping Gaussians: Bayes accuracy ≈ 0.71
    assert not pred.requires_grad


def test_penalty_flattens_the_logit_towards_unit_slope():
    """True |∇ log ratio| = |μ_E − μ_O| ≈ 1.12; with the penalty the mean gradient norm is closer
    to 1 and the logit range shrinks."""
    free, mu_e, mu_o, _ = _fit(gradient_penalty=0.0, steps=300)
    pen, _, _, out = _fit(gradient_penalty=10.0, steps=300)
    x = _grid()
    td = TensorDict({"x": x}, [x.shape[0]])
    assert pen.log_ratio(td).std() < free.log_ratio(td).std()
    assert out["gradient_penalty"].item() < 0.05


def _two_key_discriminator():
    torch.manual_seed(3)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 1))

        def forward(self, a, b):
            return self.body(torch.cat([a, b.flatten(-2)], -1))

    return TensorDictModule(Net(), in_keys=["a", ("nested", "b")], out_keys=["logit"])


def _two_key_batch(b=6):
    gen = torch.Generator().manual_seed(4)

    def sub():
        return {
            "a": torch.randn(b, 1, generator=gen),
            "nested": {"b": torch.randn(b, 2, 2, generator=gen)},
        }

    return TensorDict({"expert": sub(), "offline": sub()}, batch_size=[b])


def test_penalty_matches_independent_torch_func_computation():
    disc = _two_key_discriminator().double()
    td = _two_key_batch().double()
    loss = StateDiscriminatorLoss(disc, gradient_penalty=10.0)
    mix = torch.rand(6, 1, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    gp, norms = loss.penalty(td, mix=mix)

    # Independent: interpolate the flattened concatenation, differentiate with torch.func.
    body = disc.module.body
    params = dict(body.named_parameters())

    def flat(sub):
        return torch.cat([sub["a"], sub["nested", "b"].flatten(-2)], -1)

    x_hat = mix * flat(td["expert"]) + (1 - mix) * flat(td["offline"])

    def ref_penalty(p):
        def logit(x):
            return torch.func.functional_call(body, p, (x,)).squeeze()

        grads = torch.func.vmap(torch.func.grad(logit))(x_hat)
        return (grads.norm(dim=-1) - 1).pow(2).mean(), grads.norm(dim=-1)

    ref, ref_norms = ref_penalty(params)
    torch.testing.assert_close(norms, ref_norms)
    torch.testing.assert_close(gp, ref)
    # The penalty trains the discriminator (double backward): parameter gradients agree.
    theta = loss.discriminator_params.flatten_keys(".")
    names = {n: next(k for k in theta.keys() if k.endswith("body." + n)) for n in params}
    g_loss = torch.autograd.grad(gp, [theta[names[n]] for n in params], allow_unused=True)
    g_ref = torch.autograd.grad(ref, list(params.values()), allow_unused=True)
    for name, a, b in zip(params, g_loss, g_ref, strict=True):
        if name == "2.bias":  # the output bias does not change ∇_x logit
            assert a is None and b is None
        else:
            torch.testing.assert_close(a, b)
            assert a.abs().max() > 0


def test_forward_uses_seeded_interpolation_and_reports_metadata():
    disc = _two_key_discriminator()
    td = _two_key_batch()
    a = StateDiscriminatorLoss(disc, generator=torch.Generator().manual_seed(7))
    out = a(td)
    mix = torch.rand(6, 1, generator=torch.Generator().manual_seed(7))
    gp, _ = a.penalty(td, mix=mix)
    torch.testing.assert_close(out["gradient_penalty"], gp.detach())
    logits = torch.cat([a.log_ratio(td["expert"]), a.log_ratio(td["offline"])]).squeeze(-1)
    bce = nn.functional.binary_cross_entropy_with_logits(
        logits, torch.cat([torch.ones(6), torch.zeros(6)]), reduction="none"
    )
    expect = bce[:6].mean() + bce[6:].mean() + 10.0 * gp
    torch.testing.assert_close(out["loss_discriminator"], expect)
    acc = torch.cat([logits[:6] > 0, logits[6:] <= 0]).float().mean()
    torch.testing.assert_close(out["accuracy"], acc)
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss"))
    assert ("expert", "nested", "b") in a.in_keys and ("offline", "a") in a.in_keys


def test_set_keys_and_bad_input():
    disc = _two_key_discriminator()
    loss = StateDiscriminatorLoss(disc)
    td = _two_key_batch()
    renamed = TensorDict({"demo": td["expert"], "mixture": td["offline"]}, batch_size=[6])
    with pytest.raises(KeyError, match="expert"):
        loss(renamed)
    loss.set_keys(expert="demo", offline="mixture")
    assert ("demo", "a") in loss.in_keys
    assert torch.isfinite(loss(renamed)["loss_discriminator"])
    bad = renamed.clone()
    bad["mixture"] = TensorDict(
        {"a": torch.zeros(6, 2), "nested": {"b": torch.zeros(6, 2, 2)}}, [6]
    )
    with pytest.raises(ValueError, match="'a'"):
        loss(bad)
    with pytest.raises(ValueError, match="gradient_penalty"):
        StateDiscriminatorLoss(disc, gradient_penalty=-1.0)
