"""nav2 / ROS map_server maps: a YAML file plus an image (spec: formats/nav2-map.md).

Rasters here are (H, W) occupancy probabilities with row 0 at the LOWEST y and NaN for unknown;
images have their top row at the highest y; ``origin`` is the lower-left corner of the lower-left
pixel. The reader reproduces what nav2's map_server (``nav2_map_server/src/map_io.cpp``) makes
of a map, so a written map can be checked the way a robot will load it.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from abhm_cli.atomic import OutputSet, atomic_open, atomic_path, output_set_active
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.png import PngWriter

__all__ = ["write_nav2_map", "read_nav2_map", "trinary_classes", "Nav2ImageWriter", "nav2_image_path",
           "write_nav2_yaml", "yaml_thresholds", "MODES", "MAX_TRINARY_FREE_THRESH", "OCCUPIED_THRESH",
           "FREE_THRESH", "NAV2_UNKNOWN"]

MODES = ("trinary", "scale", "raw")
OCCUPIED_PIXEL = 0
FREE_PIXEL = 254
UNKNOWN_PIXEL = 205
RAW_UNKNOWN_PIXEL = 255
# map_server reads grey 205 as occupancy (255 - 205) / 255 = 0.19608 and calls it free when that is
# below free_thresh: a trinary map must say free_thresh <= 0.196 or its unknown space turns free.
MAX_TRINARY_FREE_THRESH = 0.196
# ... and it reads free grey 254 as 1/255, which must stay below free_thresh to read as free.
MIN_TRINARY_FREE_THRESH = 1.0 / 255.0
# What every trinary YAML says, whatever thresholds classified the map (nav2's map_saver does the same
# since navigation2 #5278): its pixels are 0 / 254 / 205, and these thresholds read them back.
OCCUPIED_THRESH = 0.65
FREE_THRESH = MAX_TRINARY_FREE_THRESH
# The pixel value of an unknown cell in each mode (scale: alpha 0).
NAV2_UNKNOWN = {"trinary": UNKNOWN_PIXEL, "scale": "alpha 0", "raw": RAW_UNKNOWN_PIXEL}
REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")


# --- writing ---------------------------------------------------------------------------------


def write_nav2_map(yaml_path: Path, prob: np.ndarray, resolution: float, origin: tuple[float, float],
                   *, mode: str = "trinary", occupied_thresh: float = OCCUPIED_THRESH, free_thresh: float = FREE_THRESH,
                   unknown: np.ndarray | None = None) -> Path:
    """Write ``prob`` as a map_server map; returns the image path (same stem as ``yaml_path``).

    ``occupied_thresh`` / ``free_thresh`` classify the cells; a trinary YAML always says nav2's 0.65 /
    0.196 (``yaml_thresholds``). trinary (PGM): p >= occupied_thresh -> 0, p <= free_thresh -> 254,
    otherwise 205; raw (PGM):
    round(100 p), the occupancy percent map_server passes through, 255 unknown; scale (RGBA PNG):
    grey round(255 (1 - p)), alpha 0 where unknown. NaN or ``unknown`` cells are unknown.
    The image and the YAML are committed together (atomic.OutputSet), so a YAML never names a
    missing image. ``Nav2ImageWriter`` writes the image tile by tile for rasters of any size.
    """
    yaml_path = Path(yaml_path)
    p = _check_raster(prob)
    image_path = nav2_image_path(yaml_path, mode, resolution, origin, occupied_thresh, free_thresh)
    with OutputSet() if not output_set_active() else contextlib.nullcontext():
        with atomic_path(image_path) as tmp, open(tmp, "wb") as handle:
            writer = Nav2ImageWriter(handle, p.shape[1], p.shape[0], mode, occupied_thresh, free_thresh)
            writer.write_tile(p, unknown)
            writer.close()
        write_nav2_yaml(yaml_path, image_path.name, mode, resolution, origin, occupied_thresh, free_thresh)
    return image_path


def nav2_image_path(yaml_path: Path, mode: str, resolution: float, origin: tuple[float, float],
                    occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> Path:
    """The image beside ``yaml_path`` (.pgm, or .png in scale mode), after checking the map's
    parameters as map_server would read them (UsageError)."""
    yaml_path = Path(yaml_path)
    _check_parameters(yaml_path, resolution, origin, mode, occupied_thresh, free_thresh)
    image_path = yaml_path.with_suffix(".png" if mode == "scale" else ".pgm")
    if image_path == yaml_path:
        raise UsageError(yaml_path, "the map YAML needs its own name (e.g. map.yaml), not the image's")
    return image_path


def yaml_thresholds(mode: str, occupied_thresh: float, free_thresh: float) -> tuple[float, float]:
    """(occupied_thresh, free_thresh) the YAML says: the trinary pixels' fixed pair, else those that
    classified the map (map_server thresholds and rescales a scale map with them; raw ignores them)."""
    return (OCCUPIED_THRESH, FREE_THRESH) if mode == "trinary" else (occupied_thresh, free_thresh)


def write_nav2_yaml(yaml_path: Path, image_name: str, mode: str, resolution: float, origin: tuple[float, float],
                    occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> None:
    """The map YAML; the thresholds are those that classified the map (see ``yaml_thresholds``)."""
    occupied, free = yaml_thresholds(mode, occupied_thresh, free_thresh)
    with atomic_open(yaml_path, "w", encoding="utf-8") as handle:
        handle.write(_yaml_text(image_name, mode, resolution, origin, occupied, free))


class Nav2ImageWriter:
    """The map image, written tile by tile: tiles come top (highest y) first, each with its rows
    lowest y first like every raster here; PGM for trinary and raw, RGBA PNG for scale."""

    def __init__(self, handle: BinaryIO, width: int, height: int, mode: str, occupied_thresh: float = 0.65,
                 free_thresh: float = 0.196) -> None:
        self.mode, self.occupied, self.free = mode, occupied_thresh, free_thresh
        self.width, self.height, self.rows = width, height, 0
        self.handle = handle
        self._png = PngWriter(handle, width, height, "RGBA") if mode == "scale" else None
        if self._png is None:
            handle.write(f"P5\n{width} {height}\n255\n".encode("ascii"))

    def write_tile(self, prob: np.ndarray, unknown: np.ndarray | None = None) -> None:
        p = _check_raster(prob)
        if p.shape[1] != self.width:
            raise ValueError(f"tile of width {p.shape[1]} for a map {self.width} wide")
        mask = np.isnan(p) if unknown is None else np.isnan(p) | _check_mask(unknown, p.shape)
        if self._png is not None:
            self._png.write_rows(_scale_pixels(p, mask))
        else:
            pixels = _trinary_pixels(p, mask, self.occupied, self.free) if self.mode == "trinary" \
                else _raw_pixels(p, mask)
            self.handle.write(np.ascontiguousarray(pixels, dtype=np.uint8).tobytes())
        self.rows += p.shape[0]

    def close(self) -> None:
        if self._png is not None:
            self._png.close()
        elif self.rows != self.height:
            raise ValueError(f"{self.rows} of {self.height} map rows written")


def _check_raster(prob: np.ndarray) -> np.ndarray:
    p = np.asarray(prob, dtype=np.float64)
    if p.ndim != 2 or p.size == 0:
        raise ValueError(f"prob must be a non-empty (H, W) raster, got shape {p.shape}")
    known = p[~np.isnan(p)]
    if known.size and (known.min() < 0.0 or known.max() > 1.0):
        raise ValueError("prob must hold probabilities in [0, 1] (NaN for unknown)")
    return p


def _check_mask(mask: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    m = np.asarray(mask, dtype=bool)
    if m.shape != shape:
        raise ValueError(f"unknown mask has shape {m.shape}, the raster {shape}")
    return m


def _check_parameters(path: Path, resolution: float, origin: tuple[float, float], mode: str,
                      occupied: float, free: float) -> None:
    def bad(message: str) -> None:
        raise UsageError(path, message)

    if mode not in MODES:
        bad(f"map mode must be one of {', '.join(MODES)}, not {mode!r}")
    if not (math.isfinite(resolution) and resolution > 0):
        bad("map resolution must be a positive number of metres per pixel")
    if len(origin) != 2 or not all(math.isfinite(float(v)) for v in origin):
        bad("map origin must be two finite numbers (x, y)")
    # The classification thresholds; a trinary YAML says 0.65 / 0.196 whatever they are, which reads
    # the pixels back exactly (the 0.196 trap below cannot arise).
    if not 0.0 < free < occupied < 1.0:
        bad(f"need 0 < free_thresh < occupied_thresh < 1, got {free} and {occupied}")


def trinary_classes(p: np.ndarray, occupied_thresh: float = OCCUPIED_THRESH,
                    free_thresh: float = FREE_THRESH) -> tuple[np.ndarray, np.ndarray]:
    """(free, occupied) masks of a trinary map: p <= free_thresh, p >= occupied_thresh (occupied wins
    when the two overlap); NaN is neither (unknown)."""
    p = np.asarray(p)
    with np.errstate(invalid="ignore"):
        occupied = p >= occupied_thresh
        free = (p <= free_thresh) & ~occupied
    return free, occupied


def _trinary_pixels(p: np.ndarray, unknown: np.ndarray, occupied: float, free: float) -> np.ndarray:
    pixels = np.full(p.shape, UNKNOWN_PIXEL, dtype=np.uint8)
    free_cells, occupied_cells = trinary_classes(p, occupied, free)
    pixels[free_cells] = FREE_PIXEL
    pixels[occupied_cells] = OCCUPIED_PIXEL
    pixels[unknown] = UNKNOWN_PIXEL
    return pixels[::-1]


def _raw_pixels(p: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    pixels = np.rint(np.where(unknown, 0.0, p) * 100.0).astype(np.uint8)
    pixels[unknown] = RAW_UNKNOWN_PIXEL
    return pixels[::-1]


def _scale_pixels(p: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    # RGBA like nav2's map_saver (GraphicsMagick mishandles grey+alpha PNGs, see map_io.cpp).
    grey = np.rint(255.0 * (1.0 - np.where(unknown, 0.5, p))).astype(np.uint8)
    rgba = np.empty(p.shape + (4,), dtype=np.uint8)
    rgba[..., :3] = grey[..., None]
    rgba[..., 3] = np.where(unknown, 0, 255)
    return rgba[::-1]


def _yaml_float(value: float) -> str:
    """repr, but always with a '.' in the mantissa: PyYAML (YAML 1.1) reads 1e-05 as a string."""
    text = repr(float(value))
    if "e" in text and "." not in text.split("e")[0]:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def _yaml_text(image_name: str, mode: str, resolution: float, origin: tuple[float, float],
               occupied: float, free: float) -> str:
    name = image_name if re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", image_name) else json.dumps(image_name)
    x, y = (float(v) for v in origin)
    return (
        f"image: {name}\n"
        f"mode: {mode}\n"
        f"resolution: {_yaml_float(resolution)}\n"
        f"origin: [{_yaml_float(x)}, {_yaml_float(y)}, 0.0]\n"
        f"negate: 0\n"
        f"occupied_thresh: {_yaml_float(occupied)}\n"
        f"free_thresh: {_yaml_float(free)}\n"
    )


# --- reading ---------------------------------------------------------------------------------


def read_nav2_map(yaml_path: Path, *, interpret: bool = True) -> tuple[np.ndarray, dict]:
    """Load a map as map_server does: (probability raster, row 0 lowest y, NaN unknown; YAML dict).

    With ``interpret`` (the default) cells are what map_server publishes, divided by 100: trinary
    1 / 0 / NaN; scale 1 above occupied_thresh, 0 below free_thresh, else the rescaled value
    rint(100 (occ - free) / (occupied - free)) / 100, NaN where not opaque; raw v / 100 for pixel
    values v <= 100, else NaN. With ``interpret=False``, trinary and scale give each pixel's
    occupancy before thresholding (``1 - shade``, or ``shade`` when negated).
    """
    yaml_path = Path(yaml_path)
    meta, lines = _load_yaml(yaml_path)
    params = _parameters(yaml_path, meta, lines)
    image_path = Path(params["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    colour, alpha = _load_pixels(image_path, yaml_path)
    grid = _interpret(colour, alpha, params, interpret)
    return np.ascontiguousarray(grid[::-1]), meta


def _load_yaml(path: Path) -> tuple[dict, dict[str, int]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(path, f"{where}not valid YAML: {problem}") from None
    if not isinstance(data, dict) or not isinstance(node, yaml.MappingNode):
        raise InputError(path, "a map YAML must be a mapping of keys (image, resolution, origin, ...)")
    lines = {str(k.value): k.start_mark.line + 1 for k, _ in node.value if isinstance(k, yaml.ScalarNode)}
    return data, lines


def _parameters(path: Path, meta: dict, lines: dict[str, int]) -> dict[str, Any]:
    def bad(key: str, message: str) -> InputError:
        return InputError(path, f"line {lines.get(key, '?')}: {key}: {message}")

    for key in REQUIRED_KEYS:
        if key not in meta:
            raise InputError(path, f"missing key {key!r} (map_server requires it)")

    def number(key: str) -> float:
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad(key, f"expected a number, got {value!r}")
        return float(value)

    image = meta["image"]
    if not isinstance(image, str) or not image:
        raise bad("image", "expected the image file name")
    resolution = number("resolution")
    if resolution <= 0:
        raise bad("resolution", "must be positive")
    origin = meta["origin"]
    if not (isinstance(origin, list) and len(origin) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin)):
        raise bad("origin", f"expected [x, y, yaw], got {origin!r}")
    negate = meta["negate"]
    if not isinstance(negate, (bool, int)):
        raise bad("negate", f"expected 0 or 1, got {negate!r}")
    mode = meta.get("mode", "trinary")
    if mode not in MODES:
        raise bad("mode", f"expected one of {', '.join(MODES)}, got {mode!r}")
    occupied, free = number("occupied_thresh"), number("free_thresh")
    if mode == "scale" and occupied == free:
        raise bad("free_thresh", "scale mode needs free_thresh != occupied_thresh")
    return {"image": image, "mode": mode, "negate": bool(negate), "occupied": occupied, "free": free}


def _load_pixels(image_path: Path, yaml_path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W) mean colour in [0, 1] and the alpha channel in [0, 1] (None without one)."""
    try:
        with Image.open(image_path) as img:
            img.load()
            return _channels(img, image_path)
    except FileNotFoundError:
        raise InputError(image_path, f"no such file (the image named by {yaml_path.name})") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(image_path, f"cannot read the map image: {exc}") from None


def _channels(img: Image.Image, image_path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if img.mode in ("P", "PA"):
        img = img.convert("RGBA" if img.mode == "PA" or "transparency" in img.info else "RGB")
    elif img.mode == "1":
        img = img.convert("L")
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.asarray(img, dtype=np.float64) / 65535.0, None
    if img.mode not in ("L", "LA", "RGB", "RGBA"):
        raise InputError(image_path, f"unsupported image mode {img.mode}")
    data = np.asarray(img, dtype=np.float64) / 255.0
    if data.ndim == 2:
        return data, None
    colour = data[..., 0] if img.mode == "LA" else data[..., :3].mean(axis=2)
    alpha = data[..., -1] if img.mode in ("LA", "RGBA") else None
    return colour, alpha


def _interpret(colour: np.ndarray, alpha: np.ndarray | None, params: dict[str, Any],
               interpret: bool) -> np.ndarray:
    mode, occupied, free = params["mode"], params["occupied"], params["free"]
    if mode == "raw":
        value = np.floor(colour * 255.0 + 0.5)  # std::round
        return np.where(value <= 100.0, value / 100.0, np.nan)
    shade = colour
    if mode == "trinary" and alpha is not None:
        shade = (3.0 * colour + alpha) / 4.0  # map_server averages alpha in with R, G, B
    occ = shade if params["negate"] else 1.0 - shade
    if mode == "scale":
        if alpha is not None:
            occ = np.where(alpha < 1.0, np.nan, occ)
        if not interpret:
            return occ
        between = np.rint((occ - free) / (occupied - free) * 100.0) / 100.0
        with np.errstate(invalid="ignore"):
            return np.where(occ > occupied, 1.0, np.where(occ < free, 0.0, between))
    if not interpret:
        return occ
    return np.where(occ > occupied, 1.0, np.where(occ < free, 0.0, np.nan))
