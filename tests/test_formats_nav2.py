from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats import nav2

NAN = np.nan
GOLDEN_PROB = np.array([
    [0.9, 0.1, 0.0, NAN],     # row 0: lowest y
    [0.7, 0.3, 0.196, 0.65],
    [0.5, 0.05, 1.0, 0.2],
])
GOLDEN_PIXELS = bytes([
    205, 254, 0, 205,          # top image row = raster row 2
    0, 205, 254, 0,
    0, 254, 254, 205,
])
GOLDEN_CLASSES = np.array([[1, 0, 0, NAN], [1, NAN, 0, 1], [NAN, 0, 1, NAN]])


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(a, b, equal_nan=True))


def test_golden_sample_bytes_match_writer(golden: Path, tmp_path: Path) -> None:
    pgm = (golden / "nav2_map.pgm").read_bytes()
    assert pgm == b"P5\n4 3\n255\n" + GOLDEN_PIXELS
    image = nav2.write_nav2_map(tmp_path / "nav2_map.yaml", GOLDEN_PROB, 0.25, (-1.0, 0.5))
    assert image == tmp_path / "nav2_map.pgm"
    assert image.read_bytes() == pgm
    assert (tmp_path / "nav2_map.yaml").read_text() == (golden / "nav2_map.yaml").read_text()


def test_golden_sample_reads_as_map_server_does(golden: Path) -> None:
    prob, meta = nav2.read_nav2_map(golden / "nav2_map.yaml")
    assert _same(prob, GOLDEN_CLASSES)
    assert meta == {"image": "nav2_map.pgm", "mode": "trinary", "resolution": 0.25,
                    "origin": [-1.0, 0.5, 0.0], "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196}
    raw_occ, _ = nav2.read_nav2_map(golden / "nav2_map.yaml", interpret=False)
    assert raw_occ[0, 3] == pytest.approx(50 / 255)  # unknown grey 205 -> 0.19608 > 0.196


def test_trinary_yaml_says_nav2s_thresholds_whatever_classified_the_map(tmp_path: Path) -> None:
    """navigation2 #5278: classify with the user's thresholds, write 0.65 / 0.196 into a trinary YAML."""
    prob = np.array([[0.0, 0.2, 0.24, 0.3, 0.45, 0.55, 0.7, NAN]])
    nav2.write_nav2_map(tmp_path / "m.yaml", prob, 0.1, (0, 0), occupied_thresh=0.5, free_thresh=0.25)
    meta = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert (meta["occupied_thresh"], meta["free_thresh"]) == (0.65, 0.196)
    cells, _ = nav2.read_nav2_map(tmp_path / "m.yaml")  # as map_server reads it
    np.testing.assert_array_equal(cells, [[0.0, 0.0, 0.0, NAN, NAN, 1.0, 1.0, NAN]])
    # the classes are the user's (free p <= 0.25, occupied p >= 0.5) and unknown never reads free
    nav2.write_nav2_map(tmp_path / "s.yaml", prob, 0.1, (0, 0), mode="scale", occupied_thresh=0.5, free_thresh=0.25)
    meta = yaml.safe_load((tmp_path / "s.yaml").read_text())
    assert (meta["occupied_thresh"], meta["free_thresh"]) == (0.5, 0.25)   # scale: map_server applies them


def test_the_unknown_trap_of_a_trinary_yaml_with_free_thresh_0_25(tmp_path: Path) -> None:
    """A trinary map described with nav2's saver default 0.25 turns unknown (grey 205) into free:
    the trap abhm avoids by always writing 0.196."""
    nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB, 0.1, (0, 0))
    text = (tmp_path / "m.yaml").read_text().replace("free_thresh: 0.196", "free_thresh: 0.25")
    (tmp_path / "m.yaml").write_text(text)
    trapped, _ = nav2.read_nav2_map(tmp_path / "m.yaml")
    assert trapped[0, 3] == 0.0


def test_yaml_keys_origin_resolution(tmp_path: Path) -> None:
    prob = np.zeros((5, 7))
    nav2.write_nav2_map(tmp_path / "out.yaml", prob, 0.05, (-12.5, 3.0))
    meta = yaml.safe_load((tmp_path / "out.yaml").read_text())
    assert list(meta) == ["image", "mode", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"]
    assert meta["image"] == "out.pgm" and meta["mode"] == "trinary"
    assert meta["resolution"] == 0.05 and meta["origin"] == [-12.5, 3.0, 0.0] and meta["negate"] == 0
    with Image.open(tmp_path / "out.pgm") as img:
        assert img.size == (7, 5) and img.mode == "L"
    nav2.write_nav2_map(tmp_path / "tiny.yaml", prob, 1e-5, (1e-7, 0))
    tiny = yaml.safe_load((tmp_path / "tiny.yaml").read_text())
    assert tiny["resolution"] == 1e-5 and tiny["origin"][0] == 1e-7  # floats, not strings


def test_trinary_round_trip_and_flip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    prob = rng.random((9, 13))
    prob[0, :] = 1.0
    unknown = np.zeros_like(prob, dtype=bool)
    unknown[4, 4] = True
    nav2.write_nav2_map(tmp_path / "m.yaml", prob, 0.1, (0, 0), unknown=unknown)
    back, _ = nav2.read_nav2_map(tmp_path / "m.yaml")
    expected = np.where(prob >= 0.65, 1.0, np.where(prob <= 0.196, 0.0, NAN))
    expected[4, 4] = NAN
    assert _same(back, expected)
    with Image.open(tmp_path / "m.pgm") as img:
        assert (np.asarray(img)[-1] == 0).all()  # raster row 0 is the image's bottom row


def test_scale_mode_keeps_probabilities(tmp_path: Path) -> None:
    prob = np.linspace(0, 1, 12).reshape(3, 4)
    prob[1, 1] = NAN
    image = nav2.write_nav2_map(tmp_path / "s.yaml", prob, 0.1, (0, 0), mode="scale", free_thresh=0.25)
    assert image.suffix == ".png"
    with Image.open(image) as img:
        assert img.mode == "RGBA"
        assert np.asarray(img)[1, 1, 3] == 0  # raster (1, 1) -> image row 3 - 1 - 1 = 1
    occ, _ = nav2.read_nav2_map(tmp_path / "s.yaml", interpret=False)
    assert np.allclose(occ, prob, atol=0.5 / 255, equal_nan=True)
    assert np.isnan(occ[1, 1])
    cells, _ = nav2.read_nav2_map(tmp_path / "s.yaml")
    assert cells[0, 0] == 0.0 and cells[2, 3] == 1.0 and np.isnan(cells[1, 1])
    middle = prob[1, 2]  # between the thresholds: rescaled as map_server does
    assert cells[1, 2] == pytest.approx(np.rint((1 - round(255 * (1 - middle)) / 255 - 0.25) / 0.4 * 100) / 100)


def test_raw_mode_is_occupancy_percent(tmp_path: Path) -> None:
    prob = np.array([[0.0, 0.42], [1.0, NAN]])
    nav2.write_nav2_map(tmp_path / "r.yaml", prob, 0.1, (0, 0), mode="raw")
    assert (tmp_path / "r.pgm").read_bytes()[-4:] == bytes([100, 255, 0, 42])
    back, meta = nav2.read_nav2_map(tmp_path / "r.yaml")
    assert meta["mode"] == "raw"
    assert _same(back, np.array([[0.0, 0.42], [1.0, NAN]]))


def test_negate_and_alpha_trinary(tmp_path: Path) -> None:
    Image.fromarray(np.array([[0, 255]], dtype=np.uint8)).save(tmp_path / "n.png")
    (tmp_path / "n.yaml").write_text(
        "image: n.png\nresolution: 1\norigin: [0, 0, 0]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    prob, meta = nav2.read_nav2_map(tmp_path / "n.yaml")
    assert "mode" not in meta  # trinary by default
    assert _same(prob, np.array([[0.0, 1.0]]))
    # Trinary averages alpha in: a transparent black pixel reads (0 + 0 + 0 + 0) / 4 -> occupied,
    # a transparent white one (3 * 255 + 0) / 4 -> occupancy 0.25 -> unknown.
    rgba = np.array([[[0, 0, 0, 0], [255, 255, 255, 0]]], dtype=np.uint8)
    Image.fromarray(rgba).save(tmp_path / "n.png")
    text = (tmp_path / "n.yaml").read_text().replace("negate: 1", "negate: 0")
    (tmp_path / "n.yaml").write_text(text)
    prob, _ = nav2.read_nav2_map(tmp_path / "n.yaml")
    assert _same(prob, np.array([[1.0, NAN]]))


@pytest.mark.parametrize("text, match", [
    ("image: m.pgm\nresolution: 0.1\norigin: [0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
     "line 3: origin"),
    ("image: m.pgm\nresolution: 0.1\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
     "missing key 'negate'"),
    ("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
     "line 2: resolution"),
    ("image: m.pgm\nmode: fancy\nresolution: 1\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.6\nfree_thresh: 0.1\n",
     "line 2: mode"),
    ("image: [unclosed\n", "not valid YAML"),
    ("- just\n- a list\n", "mapping"),
])
def test_bad_yaml_raises_input_error(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "m.pgm").write_bytes(b"P5\n1 1\n255\n\x00")
    (tmp_path / "m.yaml").write_text(text)
    with pytest.raises(InputError, match=match) as info:
        nav2.read_nav2_map(tmp_path / "m.yaml")
    assert info.value.path == str(tmp_path / "m.yaml")


def test_missing_or_corrupt_files(tmp_path: Path, golden: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        nav2.read_nav2_map(tmp_path / "absent.yaml")
    (tmp_path / "m.yaml").write_text((golden / "nav2_map.yaml").read_text())
    with pytest.raises(InputError, match="no such file") as info:
        nav2.read_nav2_map(tmp_path / "m.yaml")
    assert info.value.path == str(tmp_path / "nav2_map.pgm")
    (tmp_path / "nav2_map.pgm").write_bytes(b"not an image")
    with pytest.raises(InputError, match="cannot read the map image"):
        nav2.read_nav2_map(tmp_path / "m.yaml")


def test_bad_write_arguments(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="mode"):
        nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB, 0.1, (0, 0), mode="fancy")
    with pytest.raises(UsageError, match="resolution"):
        nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB, 0.0, (0, 0))
    with pytest.raises(UsageError, match="0 < free_thresh < occupied_thresh < 1"):
        nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB, 0.1, (0, 0), free_thresh=0.0)
    with pytest.raises(UsageError, match="0 < free_thresh < occupied_thresh < 1"):
        nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB, 0.1, (0, 0), free_thresh=0.7)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        nav2.write_nav2_map(tmp_path / "m.yaml", GOLDEN_PROB * 2, 0.1, (0, 0))
    assert not list(tmp_path.iterdir())
