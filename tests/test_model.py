from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from abhm_cli.config import ModelSettings, PriorSettings
from abhm_cli.model.abhm import ABHM, model_from_arrays, overlap_corrected, posterior_arrays
from abhm_cli.model.build import HingePlan, make_model
from abhm_cli.model.hinges import halton, place_hinges
from abhm_cli.model.neighbours import HingeIndex
from abhm_cli.model.priors import derive_priors

BOUNDS = (-2.0, -1.0, 3.0, 2.0)


@pytest.mark.parametrize("method", ["grid", "mc", "halton", "ghalton", "sobol"])
def test_placements_fill_the_bounds(method: str) -> None:
    pos = place_hinges(method, BOUNDS, 0.5, seed=3)
    assert pos.shape == (11 * 7, 2)
    assert np.all(pos[:, 0] >= BOUNDS[0]) and np.all(pos[:, 0] <= BOUNDS[2])
    assert np.all(pos[:, 1] >= BOUNDS[1]) and np.all(pos[:, 1] <= BOUNDS[3])
    # spread over the whole box: every quadrant holds hinges
    cx, cy = 0.5, 0.5
    for qx in (pos[:, 0] < cx, pos[:, 0] >= cx):
        for qy in (pos[:, 1] < cy, pos[:, 1] >= cy):
            assert np.any(qx & qy)
    np.testing.assert_array_equal(pos, place_hinges(method, BOUNDS, 0.5, seed=3))


def test_halton_matches_the_van_der_corput_digits() -> None:
    pts = halton(4, (0, 0, 1, 1), skip=1)
    np.testing.assert_allclose(pts[:, 0], [0.5, 0.25, 0.75, 0.125])
    np.testing.assert_allclose(pts[:, 1], [1 / 3, 2 / 3, 1 / 9, 4 / 9])
    scrambled = halton(4, (0, 0, 1, 1), generalised=True, skip=1)
    np.testing.assert_allclose(scrambled[:, 1], [2 / 3, 1 / 3, 2 / 9, 8 / 9])


@pytest.mark.parametrize("mixed", [False, True])
def test_hinge_index_finds_every_hinge_whose_window_holds_the_point(mixed: bool) -> None:
    rng = np.random.default_rng(0)
    hinges = torch.as_tensor(rng.uniform(-5, 5, (400, 2)), dtype=torch.float64)
    reach = torch.as_tensor(np.where(rng.random(400) < 0.5, 0.3, 1.3) if mixed else np.full(400, 1.3))
    index = HingeIndex(hinges, reach)
    xy = torch.as_tensor(rng.uniform(-7, 7, (500, 2)), dtype=torch.float64)
    idx = index.candidates(xy)
    for i in range(xy.shape[0]):
        found = set(idx[i][idx[i] < 400].tolist())
        assert len(found) == int((idx[i] < 400).sum())  # no duplicates
        inside = ((xy[i] - hinges).abs() < reach[:, None]).all(1)
        assert set(torch.nonzero(inside).flatten().tolist()) <= found


def test_hinge_index_memory_follows_the_hinges_not_their_bounding_box() -> None:
    hinges = torch.tensor([[0.0, 0.0], [0.5, 0.2], [1e6, -1e6]], dtype=torch.float64)
    index = HingeIndex(hinges, 0.4)
    assert sum(lists.table.numel() for lists in index._lists) < 1000  # a bounding box would hold ~1e14 cells
    idx = index.candidates(torch.tensor([[1e6 + 0.1, -1e6], [0.2, 0.1], [5e5, 0.0]], dtype=torch.float64))
    assert set(idx[0].tolist()) - {3} == {2} and {0, 1} <= set(idx[1].tolist()) and set(idx[2].tolist()) == {3}


def small_model(**kwargs) -> ABHM:
    priors = derive_priors(PriorSettings(), 0.5)
    return ABHM(place_hinges("grid", BOUNDS, 0.5, 0), priors, radius=1.5, **kwargs)


def test_logit_moments_match_a_dense_computation() -> None:
    model = small_model()
    with torch.no_grad():
        model.weight_mean.normal_()
        model.weight_rho.add_(torch.rand_like(model.weight_rho) * 4.0)  # stds up to several: the prior term counts
        model.log_gamma_mean.add_(torch.randn_like(model.log_gamma_mean) * 0.3)
    xy = torch.rand(64, 2) * torch.tensor([5.0, 3.0]) + torch.tensor([-2.0, -1.0])
    mean, var = model.logit_moments(xy, model.table().pairs(xy))
    pos = model.position_mean.detach()
    gamma = torch.exp(torch.maximum(model.log_gamma_mean.detach(), model.log_gamma_floor))[:, 0, :]
    sq = (xy[:, None, :] - pos[None]) ** 2
    phi = torch.exp(-(sq * gamma[None]).sum(-1)) * (sq < 1.5**2).all(-1)  # square truncation window
    expected_mean = phi @ model.weight_mean.detach()[:, 0] + model.bias_mean.detach()
    mean_field = (phi**2) @ (model.weight_std().detach()[:, 0] ** 2)
    overlap = (phi.sum(1) ** 2 / (phi**2).sum(1)).nan_to_num(1.0).clamp(min=1.0)  # effective kernels at x
    prior = model.priors.weight_var * (phi**2).sum(1)                               # the prior's variance at x
    kernels = 1.0 / (overlap / mean_field - (overlap - 1.0) / prior)
    expected_var = kernels + torch.nn.functional.softplus(model.bias_rho.detach()) ** 2
    torch.testing.assert_close(mean, expected_mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(var, expected_var, rtol=1e-4, atol=1e-6)
    assert bool((overlap > 2).any())  # the grid's kernels overlap: the correction is exercised


def test_grid_moments_match_logit_moments() -> None:
    model = small_model()
    with torch.no_grad():
        model.weight_mean.normal_()
        model.weight_rho.add_(torch.randn_like(model.weight_rho) * 0.5)
    xs, ys = torch.linspace(-2.0, 3.0, 23), torch.linspace(-1.0, 2.0, 17)
    grid_mean, grid_var = model.grid_moments(xs, ys)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1)
    mean, var = model.logit_moments(xy, model.table().pairs(xy))
    torch.testing.assert_close(grid_mean.reshape(-1), mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(grid_var.reshape(-1), var, rtol=1e-4, atol=1e-6)


def test_overlapping_kernels_do_not_multiply_the_variance() -> None:
    """k coincident identical kernels are one feature: the data fix only their weights' sum, and under
    the mean field their variances add up to k times what that sum's posterior allows. With precision
    Lambda = a 11^T + I / prior_var over the k weights, the exact variance of f = phi sum w is
    phi^2 1^T Lambda^-1 1; each mean-field weight has variance 1 / (a + 1 / prior_var). Kernels that do
    not overlap keep their variance, and so do weights still at their prior."""
    k, a, prior_var, phi0 = 4, 3.0, 100.0, 0.6
    exact = phi0**2 * torch.ones(k) @ torch.linalg.inv(a * torch.ones(k, k) + torch.eye(k) / prior_var) @ torch.ones(k)
    s2 = torch.full((k,), 1.0 / (a + 1.0 / prior_var))
    phi = torch.tensor([[phi0] * k, [0.8, 0.0, 0.0, 0.0], [0.0] * k])
    var = overlap_corrected((phi**2) @ s2, phi.sum(1), (phi**2).sum(1), prior_var)
    torch.testing.assert_close(var[0], exact)
    torch.testing.assert_close(var[1:], torch.tensor([0.64 * s2[0], 0.0]))
    at_prior = overlap_corrected(torch.tensor([k * phi0**2 * prior_var]), torch.tensor([k * phi0]),
                                 torch.tensor([k * phi0**2]), prior_var)
    torch.testing.assert_close(at_prior, torch.tensor([k * phi0**2 * prior_var]))


def test_gauss_hermite_predictive_matches_sampling() -> None:
    model = small_model()
    with torch.no_grad():
        model.weight_mean.normal_(0, 2)
        model.weight_rho.fill_(1.0)
    xy = torch.rand(16, 2) * 2
    table = model.table()
    p, v = model.predict(xy, table)
    mean, var = model.logit_moments(xy, table.pairs(xy))
    draws = torch.sigmoid(mean + var.sqrt() * torch.randn(200_000, 16))
    torch.testing.assert_close(p, draws.mean(0), atol=3e-3, rtol=0)
    torch.testing.assert_close(v, draws.var(0), atol=3e-3, rtol=0)


def test_posterior_round_trips_through_arrays() -> None:
    model = small_model(fixed_lengthscales=[1.0, 0.3])
    with torch.no_grad():
        model.weight_mean.normal_()
    arrays = posterior_arrays(model)
    again = model_from_arrays(arrays, model.priors, model.radius, aggregated=True, learn_positions=True,
                              learn_lengthscales=False, priors_spacing=model.priors_spacing)
    for name, value in posterior_arrays(again).items():
        np.testing.assert_allclose(value, arrays[name], rtol=1e-5, atol=1e-6)
    assert again.kernels_per_hinge == 2
    np.testing.assert_allclose(again.lengthscales()[0, :, 0], [1.0, 0.3], rtol=1e-5)


def test_priors_are_derived_from_the_spacing() -> None:
    p = derive_priors(PriorSettings(), 0.4)
    assert p.lengthscale == pytest.approx(0.7 * 0.4) and p.position_var == pytest.approx(0.16)
    assert (p.gamma_shape - 1) / p.gamma_rate == pytest.approx(1 / (2 * 0.28**2))  # the mode at l = 0.7 s
    q = derive_priors(PriorSettings(lengthscale=0.5), 0.4)
    assert q.lengthscale == 0.5


def test_frozen_variants_have_no_trainable_kernel_parameters() -> None:
    settings = ModelSettings(hinge_spacing=0.5, placement="grid", learn_positions=False, learn_lengthscales=False)
    positions = place_hinges("grid", BOUNDS, 0.5, 0)
    model = make_model(HingePlan(positions, np.full(len(positions), 0.5), len(positions), 0), settings, 0.3)
    assert model.trainable_rows() == {"weights": slice(0, 2)}  # the bias stays at the occupied fraction
    assert model.bias_mean.item() == pytest.approx(math.log(0.3 / 0.7), rel=1e-5)


@pytest.mark.parametrize("bitmap", [True, False])
def test_swept_cells_are_every_cell_the_segments_pass_through(bitmap: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    from abhm_cli.model import hinges

    if not bitmap:
        monkeypatch.setattr(hinges, "BITMAP_CELLS", 0)  # the sorted-keys path a far outlier takes
    rng = np.random.default_rng(0)
    origins = rng.uniform(-5, 5, (300, 2))
    angle = rng.uniform(0, 2 * np.pi, 300)
    directions = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    lengths = rng.uniform(0, 4, 300)
    got = {tuple(c) for c in np.floor(hinges.swept_cells(origins, directions, lengths, 0.3, chunk=97) / 0.3).astype(int)}
    expected = set()
    for o, d, n in zip(origins, directions, lengths):
        for t in np.append(np.arange(0, n, 0.15), n):
            expected.add(tuple(np.floor((o + t * d) / 0.3).astype(int)))
    assert got == expected


def test_data_placement_follows_the_samples_not_their_bounding_box() -> None:
    from abhm_cli.model.build import plan_hinges
    from abhm_cli.scan import FreeSegments, LabelledPoints, Samples

    hits = LabelledPoints(np.zeros(3), np.array([0.0, 0.05, 1e4]), np.array([0.0, 0.0, 1e4]), np.ones(3), np.arange(3))
    free = FreeSegments(np.zeros(1, np.int32), np.ones(1, np.float32), np.zeros(1, np.float32), np.full(1, 2.0, np.float32),
                        np.full(1, 2, np.int32), np.zeros(1), np.full(1, -2.0), np.zeros(1))
    plan = plan_hinges(Samples(hits, free), (-3.0, -1.0, 1e4 + 1, 1e4 + 1), ModelSettings(), 0)
    # a handful of open cells along the segment and at the hits, two surface cells: not 1e9 cells of a box
    assert 8 <= plan.open_hinges <= 12 and plan.surface_hinges == 2
    assert set(np.round(plan.spacing, 6)) == {0.35, 0.1}
