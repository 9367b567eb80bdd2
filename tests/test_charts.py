from __future__ import annotations

import math

import numpy as np

from abhm_cli import charts
from abhm_cli.render import PALETTE


def test_roc_image_draws_each_curve() -> None:
    fpr = np.array([0.0, 0.0, 1.0])
    tpr = np.array([0.0, 1.0, 1.0])
    image = charts.roc_image({"abhm": (fpr, tpr, 0.973), "ogm": (np.array([0.0, 1.0]), np.array([0.0, 1.0]), 0.5)})
    assert image.size == (480, 480) and image.mode == "RGB"
    pixels = np.asarray(image).astype(int)
    first, second = PALETTE[0], PALETTE[1]
    assert (np.all(pixels == first, axis=2)).sum() > 200
    assert (np.all(pixels == second, axis=2)).sum() > 200


def test_line_plot_handles_nan_and_constant() -> None:
    xs = np.arange(100.0)
    ys = -1e5 + xs ** 2
    ys[10] = np.nan
    image = charts.line_plot(xs, ys, "ELBO", "iteration", "ELBO", size=(320, 240))
    assert image.size == (320, 240)
    blue = np.all(np.asarray(image).astype(int) == PALETTE[0], axis=2)
    assert blue.sum() > 100
    assert charts.line_plot(xs, np.ones(100), "c", "x", "y").size == (640, 400)


def test_line_chart_draws_every_series_on_log_axes_with_a_reference_line() -> None:
    xs = [1e3, 1e4, 1e5, 1e6]
    image = charts.line_chart([("build", xs, [1.0, 8.0, 70.0, 650.0]), ("loop", xs, [0.5, 5.0, 50.0, float("nan")])],
                              title="t", xlabel="samples", ylabel="seconds", logx=True, logy=True,
                              hlines=[(100.0, "limit")], size=(400, 300))
    assert image.size == (400, 300) and image.mode == "RGB"
    pixels = np.asarray(image).astype(int)
    for colour in PALETTE[:2]:
        assert np.all(pixels == colour, axis=2).sum() > 100


def test_line_chart_without_usable_points_says_so() -> None:
    image = charts.line_chart([("a", [0.0, -1.0], [math.nan, 2.0])], title="t", xlabel="x", ylabel="y", logx=True)
    pixels = np.asarray(image).astype(int)
    assert np.all(pixels == (200, 0, 0), axis=2).any() and not np.all(pixels == PALETTE[0], axis=2).any()


def test_side_by_side_keeps_each_chart() -> None:
    a = charts.line_chart([("a", [1, 2], [1, 2])], title="a", xlabel="x", ylabel="y", size=(300, 200))
    b = charts.line_chart([("b", [1, 2], [2, 1])], title="b", xlabel="x", ylabel="y", size=(250, 220))
    sheet = charts.side_by_side([a, b])
    assert sheet.size == (550, 220)
    assert np.array_equal(np.asarray(sheet)[:200, :300], np.asarray(a))
