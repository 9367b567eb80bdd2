from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from abhm_cli import render
from abhm_cli.errors import UsageError


def _bottom_occupied(h: int = 6, w: int = 8) -> np.ndarray:
    prob = np.zeros((h, w))
    prob[0] = 1.0  # row 0 is the lowest y
    return prob


def test_grey_image_values_flip_and_nan() -> None:
    prob = _bottom_occupied()
    prob[3, 2] = np.nan
    prob[4, 5] = 0.5
    image = render.grey_image(prob)
    assert image.mode == "L" and image.size == (8, 6)
    pixels = np.asarray(image)
    assert (pixels[-1] == 0).all()           # occupied row 0 -> bottom of the image, black
    assert pixels[0, 0] == 255               # free -> white
    assert pixels[6 - 1 - 3, 2] == 205       # NaN -> map_server unknown grey
    assert pixels[6 - 1 - 4, 5] == 128       # 255 * (1 - 0.5) rounded


def test_colour_image_ends_and_flip() -> None:
    image = render.colour_image(_bottom_occupied())
    assert image.mode == "RGB" and image.size == (8, 6)
    pixels = np.asarray(image).astype(int)
    red, blue = pixels[-1, 0], pixels[0, 0]
    assert red[0] > 150 and red[2] < 60      # occupied: red
    assert blue[2] > 120 and blue[0] < 80    # free: blue
    mid = np.asarray(render.colour_image(np.full((1, 1), 0.5)))[0, 0].astype(int)
    assert mid.min() > 180                   # uncertain: pale (white/yellow)
    nan = np.asarray(render.colour_image(np.full((1, 1), np.nan)))[0, 0]
    assert tuple(nan) == render.NAN_RGB


def test_variance_image_scale_and_vmax() -> None:
    var = np.linspace(0.0, 1.0, 101).reshape(1, 101)
    pixels = np.asarray(render.variance_image(var, vmax=1.0)).astype(int)
    assert tuple(pixels[0, 0]) == tuple(render.VIRIDIS_LUT[0])
    assert tuple(pixels[0, -1]) == tuple(render.VIRIDIS_LUT[255])
    # Brightness rises monotonically along a viridis ramp.
    luminance = pixels[0] @ np.array([0.299, 0.587, 0.114])
    assert (np.diff(luminance) >= -1.0).all()
    # Default vmax is the 99th percentile: one outlier does not wash the rest out.
    spiky = np.zeros((20, 50))
    spiky[0, 0] = 1e6
    spiky[10:] = 1.0
    top = np.asarray(render.variance_image(spiky))
    assert tuple(top[0, 0]) == tuple(render.VIRIDIS_LUT[255])  # rows 10.. (flipped to the top) saturate
    assert tuple(top[-1, 1]) == tuple(render.VIRIDIS_LUT[0])
    assert render.variance_image(np.full((2, 2), np.nan)).size == (2, 2)


def test_hinge_image_markers_colours_and_size() -> None:
    positions = np.array([[2.0, 2.0], [8.0, 2.0]])
    lengthscales = np.array([[0.2, 0.2], [1.0, 1.0]])
    image = render.hinge_image(positions, lengthscales, (0.0, 0.0, 10.0, 5.0), pixels_per_metre=20)
    assert image.mode == "RGB"
    assert image.size[0] > 200 and image.size[1] >= 100  # 200 x 100 map plus the colour bar
    pixels = np.asarray(image).astype(int)
    small = pixels[100 - 40, 40]   # y = 2 m -> row (5 - 2) * 20 = 60
    large = pixels[100 - 40, 160]
    assert small[2] > small[0]     # smallest lengthscale: blue
    assert large[0] > large[2]     # largest: red
    # The large marker (radius 0.5 * 1 m * 20 px = 10 px) covers a pixel 8 px away; the small does not.
    assert (pixels[60, 168] == large).all()
    assert (pixels[60, 48] == 255).all()


def test_hinge_image_background_is_faint_and_flipped() -> None:
    background = _bottom_occupied(10, 20)  # covers the bounds at 2 px per cell
    image = render.hinge_image(np.zeros((0, 2)), np.zeros((0, 2)), (0, 0, 10, 5), 4, background=background)
    pixels = np.asarray(image).astype(int)
    assert 120 < pixels[19, 5, 0] < 255    # bottom row: occupied, faint grey not black
    assert pixels[0, 5, 0] == 255          # top: free, white
    with pytest.raises(ValueError):
        render.hinge_image(np.zeros((3, 2)), np.zeros((2, 2)), (0, 0, 1, 1))


def test_save_image_atomic_and_format_from_suffix(tmp_path: Path) -> None:
    image = render.grey_image(_bottom_occupied())
    render.save_image(image, tmp_path / "map.png")
    render.save_image(render.colour_image(_bottom_occupied()), tmp_path / "sub" / "map.jpg")
    with Image.open(tmp_path / "map.png") as png:
        assert png.format == "PNG" and png.size == (8, 6)
    with Image.open(tmp_path / "sub" / "map.jpg") as jpg:
        assert jpg.format == "JPEG"
    with pytest.raises(UsageError):
        render.save_image(image, tmp_path / "map.unknown")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png", "sub"]  # no temporary left
