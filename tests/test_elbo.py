"""The hand-written ELBO gradient (model/elbo.py) against autograd through the same loss and draws."""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn.functional import softplus

from abhm_cli.config import PriorSettings
from abhm_cli.model.abhm import ABHM
from abhm_cli.model.elbo import HingeConstants, elbo_gradient, touched_hinges
from abhm_cli.model.hinges import place_hinges
from abhm_cli.model.kernel_sum import kernel_sum_pairs
from abhm_cli.model.priors import derive_priors


def kl_normal(mean: torch.Tensor, std: torch.Tensor, prior_mean, prior_var) -> torch.Tensor:
    var = torch.as_tensor(prior_var, dtype=mean.dtype)
    return (0.5 * torch.log(var) - torch.log(std) + (std**2 + (mean - prior_mean) ** 2) / (2 * var) - 0.5).sum()


def kl_lognormal_gamma(mu: torch.Tensor, sigma: torch.Tensor, shape: float, rate) -> torch.Tensor:
    entropy = mu + 0.5 + torch.log(sigma) + 0.5 * math.log(2 * math.pi)
    expected_log_prior = shape * torch.log(rate) - math.lgamma(shape) + (shape - 1) * mu - rate * torch.exp(mu + 0.5 * sigma**2)
    return (-entropy - expected_log_prior).sum()


def test_reference_kl_terms_match_monte_carlo_and_torch() -> None:
    torch.manual_seed(0)
    mu, sigma = torch.tensor([-1.0, 0.5]), torch.tensor([0.3, 0.8])
    shape, rate = 2.0, torch.tensor(3.0)
    z = mu + sigma * torch.randn(400_000, 2)
    log_q = torch.distributions.LogNormal(mu, sigma).log_prob(torch.exp(z))
    log_p = torch.distributions.Gamma(shape, rate).log_prob(torch.exp(z))
    mc = (log_q - log_p).mean(0).sum()
    assert float(kl_lognormal_gamma(mu, sigma, shape, rate)) == pytest.approx(float(mc), abs=0.02)
    m, s = torch.tensor([0.3]), torch.tensor([0.5])
    exact = torch.distributions.kl_divergence(torch.distributions.Normal(m, s), torch.distributions.Normal(1.0, 2.0))
    assert float(kl_normal(m, s, 1.0, 4.0)) == pytest.approx(float(exact.sum()), rel=1e-6)


def reference(model: ABHM, n: int, xy, y, point, hinge, touched, generator):
    """NLL, KL / n and d(NLL + KL / n) / d theta by autograd, drawing as elbo.data_gradient does:
    position noise, then log-gamma noise for the touched hinges only, then one logit draw a point."""
    theta = model.theta.detach().clone().requires_grad_(True)
    rows, r, m = model.rows, model.kernels_per_hinge, model.hinges
    spacing, radius = model.hinge_spacing, model.hinge_radius
    offset, pos_rho = theta[rows.position_offset].t(), theta[rows.position_rho].t()
    mean_pos = model.prior_positions + spacing[:, None] * offset
    pos_std = spacing[:, None] * softplus(pos_rho)
    log_gamma = theta[rows.log_gamma_mean].view(2, r, m).permute(2, 1, 0)
    log_gamma_std = softplus(theta[rows.log_gamma_rho].view(2, r, m).permute(2, 1, 0))
    pos = mean_pos
    if model.learn_positions:
        z = torch.zeros(m, 2)
        z[touched] = torch.randn(2, len(touched), generator=generator).t()
        cap = (0.1 * radius)[:, None]
        pos = pos + torch.clamp(pos_std * z, -cap, cap)
    lg = log_gamma
    if model.learn_lengthscales:
        zg = torch.zeros(2, r, m)
        zg[:, :, touched] = torch.randn(2 * r, len(touched), generator=generator).view(2, r, -1)
        lg = torch.maximum(lg + log_gamma_std * zg.permute(2, 1, 0), model.log_gamma_floor)
    gamma = torch.exp(lg)
    weight_mean, weight_std = theta[rows.weight_mean].t(), softplus(theta[rows.weight_rho].t())
    table = torch.cat([pos, gamma[:, :, 0], gamma[:, :, 1], weight_mean, weight_std**2, (radius**2)[:, None]], dim=1)
    mean, var = kernel_sum_pairs(xy, point, hinge, torch.cat([table, torch.zeros(1, table.shape[1])]), r)
    logits = mean + model.bias_mean + (var + softplus(model.bias_rho) ** 2).sqrt() * torch.randn(len(y), generator=generator)
    nll = torch.nn.functional.binary_cross_entropy_with_logits(logits, y)
    p = model.priors
    kl = kl_normal(weight_mean, weight_std, p.weight_mean, p.weight_var)
    if model.learn_positions:
        kl = kl + kl_normal(mean_pos, pos_std, model.prior_positions, model.prior_position_var[:, None])
    if model.learn_lengthscales:
        kl = kl + kl_lognormal_gamma(log_gamma, log_gamma_std, p.gamma_shape, model.gamma_rate[:, None, None])
    (nll + kl / n).backward()
    return nll.detach(), (kl / n).detach(), theta.grad


@pytest.mark.parametrize("kwargs", [{}, {"fixed_lengthscales": [0.6, 0.25]}, {"learn_positions": False},
                                    {"learn_lengthscales": False}])
def test_gradient_matches_autograd(kwargs) -> None:
    torch.manual_seed(0)
    bounds = (-1.0, -1.0, 3.0, 2.0)
    model = ABHM(place_hinges("grid", bounds, 0.4, 0), derive_priors(PriorSettings(), 0.4), radius=1.0,
                 hinge_spacing=0.4, priors_spacing=0.4, bias=-0.5, **kwargs)
    with torch.no_grad():  # away from the initial values, so every term has a gradient
        model.theta.add_(torch.randn_like(model.theta) * 0.3)
    xy = torch.rand(200, 2) * torch.tensor([2.0, 2.5]) + torch.tensor([-0.8, -0.8])  # hinges beyond x = 2.2 see none
    y = (xy[:, 0] > 0.6).float()
    point, hinge = model.table(0.05).pairs(xy)
    touched, local = touched_hinges(hinge, model.hinges)
    assert 0 < len(touched) < model.hinges  # some hinges sit outside every point's reach
    n = 5000
    nll, kl, grad = elbo_gradient(model, HingeConstants.of(model), n, xy, y, point, local, touched,
                                  torch.Generator().manual_seed(3))
    ref_nll, ref_kl, ref_grad = reference(model, n, xy, y, point, hinge, touched, torch.Generator().manual_seed(3))
    torch.testing.assert_close(nll, ref_nll, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(kl, ref_kl, rtol=1e-4, atol=1e-6)
    trained = torch.cat([torch.arange(rows.start, rows.stop) for rows in model.trainable_rows().values()])
    grad, ref_grad = grad[trained], ref_grad[trained]  # frozen rows are never updated
    torch.testing.assert_close(grad, ref_grad, rtol=1e-3, atol=1e-6)
    assert float(grad.abs().max()) > 1e-3
    untouched = torch.ones(model.hinges, dtype=torch.bool)
    untouched[touched] = False
    kl_only = grad[:, untouched]  # hinges no point reaches get the KL gradient only
    ref_grad_kl = ref_grad[:, untouched]
    torch.testing.assert_close(kl_only, ref_grad_kl, rtol=1e-3, atol=1e-7)


def test_touched_hinges_index_the_pairs() -> None:
    hinge = torch.tensor([5, 2, 5, 9, 2, 0])
    touched, local = touched_hinges(hinge, 12)
    assert touched.tolist() == [0, 2, 5, 9]
    assert touched[local].tolist() == hinge.tolist()
