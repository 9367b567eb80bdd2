"""The minibatch ELBO of an ABHM and its gradient, by hand.

loss = NLL + KL / n: the NLL is the mean binary cross-entropy of a minibatch, with positions and
lengthscales drawn by reparameterisation and the weights integrated out by local reparameterisation
(one logit draw per point); the KL is the closed form over every hinge.

Why by hand, not by autograd: only the hinges a minibatch touches (about a third of them on Intel)
enter its kernel sum, so their table is drawn and their data gradient computed on those columns
alone, and the KL gradient over every hinge is a few passes over contiguous rows of ``theta``. With
autograd, each of a dozen per-parameter ops ran over every hinge forward and backward: 4x the hinges
cost x2.8 a step then, x1.34 now (benchmarks/results/scaling_grid_hinges.md).
tests/test_elbo.py checks these gradients against autograd. Torch only, no I/O.
"""

from __future__ import annotations

import math
from concurrent.futures import Future
from dataclasses import dataclass

import torch
from torch.nn.functional import binary_cross_entropy_with_logits, softplus

from abhm_cli.model.abhm import ABHM, POSITION_NOISE_CAP
from abhm_cli.model.kernel_sum import kernel_sum_backward, kernel_sum_forward


@dataclass(frozen=True)
class HingeConstants:
    """Per-hinge values a step reads that do not change during training, as (M,) rows."""

    spacing: torch.Tensor
    noise_cap: torch.Tensor        # how far a drawn position may stray from its mean
    log_gamma_floor: torch.Tensor  # lengthscale cap, as a floor on log gamma
    radius2: torch.Tensor
    prior_rows: torch.Tensor       # (2, M) prior positions
    position_precision: torch.Tensor  # spacing^2 / prior position variance
    kl_constant: torch.Tensor      # the KL's terms that depend on no parameter, summed

    @classmethod
    def of(cls, model: ABHM) -> HingeConstants:
        spacing, var, p = model.hinge_spacing.clone(), model.prior_position_var, model.priors
        rows = model.rows
        constant = torch.tensor(rows.kernels * model.hinges * (0.5 * math.log(p.weight_var) - 0.5))
        if model.learn_positions:
            constant = constant + 2 * (0.5 * torch.log(var) - torch.log(spacing) - 0.5).sum()
        if model.learn_lengthscales:
            per_element = math.lgamma(p.gamma_shape) - 0.5 - 0.5 * math.log(2 * math.pi)
            constant = constant + 2 * rows.kernels * (model.hinges * per_element
                                                      - p.gamma_shape * torch.log(model.gamma_rate).sum())
        return cls(spacing, POSITION_NOISE_CAP * model.hinge_radius, model.log_gamma_floor.reshape(-1).clone(),
                   model.hinge_radius**2, model.prior_positions.t().contiguous(), spacing**2 / var,
                   constant.to(torch.float32))


def touched_hinges(hinge: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(the distinct hinges of ``hinge`` in increasing order, each pair's index among them)."""
    mark = torch.zeros(count, dtype=torch.bool)
    mark[hinge] = True
    touched = mark.nonzero().squeeze(1)
    slot = torch.empty(count, dtype=torch.int64)
    slot[touched] = torch.arange(touched.shape[0])
    return touched, slot.index_select(0, hinge)


def data_gradient(model: ABHM, consts: HingeConstants, xy: torch.Tensor, y: torch.Tensor, point: torch.Tensor,
                  local: torch.Tensor, touched: torch.Tensor,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(NLL of the minibatch ``xy``, ``y``, its gradient with respect to ``theta``'s columns
    ``touched``) for (point, hinge) pairs given as (``point``, ``local``: index into ``touched``).
    The draws come from ``generator`` in a fixed order: positions, log gammas, logits."""
    rows = model.rows
    r = rows.kernels
    count = touched.shape[0]
    th = model.theta.detach().index_select(1, touched)
    spacing = consts.spacing.index_select(0, touched)
    pos = consts.prior_rows.index_select(1, touched).addcmul_(th[rows.position_offset], spacing)
    if model.learn_positions:
        z_pos = torch.randn(2, count, generator=generator)
        noise = softplus(th[rows.position_rho]) * spacing * z_pos
        cap = consts.noise_cap.index_select(0, touched)
        unclipped = noise.abs() < cap    # where the clipped draw still depends on the std
        pos += torch.maximum(torch.minimum(noise, cap), -cap)
    log_gamma = th[rows.log_gamma_mean]
    if model.learn_lengthscales:
        z_gamma = torch.randn(2 * r, count, generator=generator)
        log_gamma = log_gamma + softplus(th[rows.log_gamma_rho]) * z_gamma
        floor = consts.log_gamma_floor.index_select(0, touched)
        above = log_gamma > floor
        log_gamma = torch.maximum(log_gamma, floor)
    gamma = torch.exp(log_gamma)
    weight_std = softplus(th[rows.weight_rho])
    cols = torch.cat([pos, gamma, th[rows.weight_mean], weight_std * weight_std,
                      consts.radius2.index_select(0, touched)[None]])
    mean, var, saved = kernel_sum_forward(xy.t().contiguous(), point, local, cols, r)
    sd = (var + softplus(model.bias_rho) ** 2).sqrt_()
    eps = torch.randn(mean.shape, generator=generator)
    logits = (mean + model.bias_mean).addcmul_(sd, eps)
    nll = binary_cross_entropy_with_logits(logits, y)
    d_logit = (torch.sigmoid(logits) - y) / y.shape[0]
    d_cols = kernel_sum_backward(saved, d_logit, d_logit * eps / (2 * sd), count)
    d_pos, d_gamma, d_wm, d_wv = d_cols.split([2, 2 * r, r, r])
    grad = torch.zeros(rows.count, count)
    grad[rows.weight_mean] = d_wm
    torch.mul(d_wv, 2 * weight_std * torch.sigmoid(th[rows.weight_rho]), out=grad[rows.weight_rho])
    if model.learn_lengthscales:
        d_log_gamma = torch.mul(d_gamma, gamma, out=grad[rows.log_gamma_mean]).mul_(above)
        torch.mul(d_log_gamma * z_gamma, torch.sigmoid(th[rows.log_gamma_rho]), out=grad[rows.log_gamma_rho])
    if model.learn_positions:
        torch.mul(d_pos, spacing, out=grad[rows.position_offset])
        torch.mul(grad[rows.position_offset] * z_pos * unclipped, torch.sigmoid(th[rows.position_rho]),
                  out=grad[rows.position_rho])
    return nll, grad


def _softplus_std(rho: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(softplus(rho), its derivative sigmoid(rho))."""
    return softplus(rho), torch.sigmoid(rho)


def kl_gradient(model: ABHM, consts: HingeConstants, out: torch.Tensor) -> torch.Tensor:
    """KL(q || prior) over every hinge; writes its gradient with respect to ``theta`` into ``out``
    (rows of frozen parameters are left as they are).

    Normal against normal for weights and positions, LogNormal against Gamma for gamma (the closed
    forms and their gradients are checked against autograd and Monte Carlo in tests/test_elbo.py),
    written as few passes over the rows as possible: this runs over every hinge at every step."""
    rows = model.rows
    p = model.priors
    th = model.theta.detach()
    # weights: N(mu, std^2) against N(m, v)
    std, d_std = _softplus_std(th[rows.weight_rho])
    diff = th[rows.weight_mean] - p.weight_mean
    inv = 1.0 / (2 * p.weight_var)
    terms = torch.log(std).neg_().addcmul_(std, std, value=inv).addcmul_(diff, diff, value=inv)
    total = terms.sum() + consts.kl_constant
    torch.mul(diff, 2 * inv, out=out[rows.weight_mean])
    torch.reciprocal(std, out=out[rows.weight_rho]).neg_().add_(std, alpha=2 * inv).mul_(d_std)
    if model.learn_positions:
        # in units of the spacing s: mean - prior = s offset, std = s softplus(rho), so with c = s^2 / v
        # KL = sum of c (softplus^2 + offset^2) / 2 - log softplus + (0.5 log v - log s - 0.5)
        c = consts.position_precision
        offset = th[rows.position_offset]
        std, d_std = _softplus_std(th[rows.position_rho])
        terms = torch.addcmul(offset * offset, std, std).mul_(0.5 * c).sub_(torch.log(std))
        total = total + terms.sum()
        torch.mul(offset, c, out=out[rows.position_offset])
        torch.reciprocal(std, out=out[rows.position_rho]).neg_().addcmul_(std, c).mul_(d_std)
    if model.learn_lengthscales:
        # LogNormal(mu, sigma) against Gamma(a, b): b E[gamma] - a mu - log sigma + constants
        shape, rate = p.gamma_shape, model.gamma_rate
        mu = th[rows.log_gamma_mean]
        sigma, d_sigma = _softplus_std(th[rows.log_gamma_rho])
        expected = torch.addcmul(mu, sigma, sigma, value=0.5).exp_().mul_(rate)
        terms = torch.add(expected, mu, alpha=-shape).sub_(torch.log(sigma))
        total = total + terms.sum()
        torch.sub(expected, shape, out=out[rows.log_gamma_mean])
        torch.mul(sigma, expected, out=out[rows.log_gamma_rho]).sub_(torch.reciprocal(sigma)).mul_(d_sigma)
    return total


def kl_term(model: ABHM, consts: HingeConstants, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(KL / n, its gradient with respect to ``theta``): the part of a step that runs over every hinge
    and does not depend on the minibatch, so it can run on another core beside ``data_gradient``."""
    grad = torch.zeros_like(model.theta)
    kl = kl_gradient(model, consts, grad) / n
    return kl, grad.mul_(1.0 / n)


def elbo_gradient(model: ABHM, consts: HingeConstants, n: int, xy: torch.Tensor, y: torch.Tensor,
                  point: torch.Tensor, local: torch.Tensor, touched: torch.Tensor, generator: torch.Generator,
                  kl: Future[tuple[torch.Tensor, torch.Tensor]] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(NLL, KL / n, gradient of NLL + KL / n with respect to ``theta``) for one minibatch of a
    training set of ``n`` samples; ``kl``: ``kl_term`` of the same parameters running on another
    thread, waited for once the minibatch part is done (the same numbers either way)."""
    nll, data = data_gradient(model, consts, xy, y, point, local, touched, generator)
    kl_value, grad = kl.result() if kl is not None else kl_term(model, consts, n)
    grad.index_add_(1, touched, data)
    return nll, kl_value, grad
