"""Point tables: labelled points ``t,x,y,occupied``, query points ``x,y`` and predictions
``x,y,occupancy,variance``. Specs: formats/csv-points.md, formats/query-points.md.

Files may hold millions of rows: the fast path hands the data lines to ``np.loadtxt`` (a C parser
in numpy >= 1.23); only when that fails or a value is out of range are the lines parsed again one
by one, to name the first bad line.
"""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO

import numpy as np

from abhm_cli.atomic import atomic_open
from abhm_cli.errors import InputError
from abhm_cli.formats.detect import is_ignorable
from abhm_cli.input_files import bounded_lines, open_text, read_stream, require_file
from abhm_cli.scan import LabelledPoints

POINTS_COLUMNS = ("t", "x", "y", "occupied")
QUERY_COLUMNS = ("x", "y")
PREDICTION_COLUMNS = ("x", "y", "occupancy", "variance", "known")
OLD_PREDICTION_COLUMNS = PREDICTION_COLUMNS[:4]  # abhm before 0.2: no known column, no unknown points
STDIN_NAME = "<stdin>"
_CHUNK_ROWS = 100_000

# A row check returns None or what is wrong with the row (values already parsed as floats).
RowCheck = Callable[[Sequence[float], Sequence[str]], "str | None"]


def read_points(path: Path) -> LabelledPoints:
    """Read a labelled-points CSV (header ``t,x,y,occupied``); points sharing a ``t`` form one scan."""
    data = _read_table(Path(path), POINTS_COLUMNS, _points_ok, _check_point)
    return LabelledPoints(data[:, 0], data[:, 1], data[:, 2], data[:, 3].astype(np.uint8))


def write_points(path: Path | IO[str], points: LabelledPoints) -> None:
    """Write labelled points with header ``t,x,y,occupied``, atomically, in the order given (or to
    an open text stream, e.g. stdout).

    The ``scan`` column is not written: a reader regroups points by ``t``.
    """
    columns = (points.t, points.x, points.y, points.occupied.astype(np.int64))
    _write_table(path, POINTS_COLUMNS, columns)


def read_query_points(path: Path | IO[str]) -> np.ndarray:
    """Read query points (header ``x,y``) as an (N, 2) float64 array, in file order; ``path`` may be
    an open text stream (stdin: read whole, errors name it ``<stdin>``)."""
    if not isinstance(path, (str, Path)):
        return _read_stream(path, QUERY_COLUMNS, _finite_xy_ok, _check_finite_xy)
    return _read_table(Path(path), QUERY_COLUMNS, _finite_xy_ok, _check_finite_xy)


def write_predictions(path: Path | IO[str], xy: np.ndarray, occupancy: np.ndarray, variance: np.ndarray,
                      known: np.ndarray | None = None) -> None:
    """Write one ``x,y,occupancy,variance,known`` row per query point, in the order given, atomically
    (or to an open text stream). ``occupancy`` is NaN where unknown; ``known`` (default: where it is
    not NaN) is written as 1 / 0."""
    xy = np.asarray(xy, dtype=np.float64)
    occupancy = np.asarray(occupancy, dtype=np.float64).reshape(-1)
    variance = np.asarray(variance, dtype=np.float64).reshape(-1)
    flags = ~np.isnan(occupancy) if known is None else np.asarray(known, dtype=bool).reshape(-1)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must have shape (N, 2), not {xy.shape}")
    if not xy.shape[0] == occupancy.shape[0] == variance.shape[0] == flags.shape[0]:
        raise ValueError(f"{xy.shape[0]} points, {occupancy.shape[0]} occupancies, {variance.shape[0]} variances, "
                         f"{flags.shape[0]} known flags")
    _write_table(path, PREDICTION_COLUMNS, (xy[:, 0], xy[:, 1], occupancy, variance, flags.astype(np.int64)))


def read_predictions(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a predictions CSV back as ``(xy (N, 2), occupancy (N,), variance (N,))`` (occupancy NaN
    where unknown); files of abhm before 0.2 (no ``known`` column) read too."""
    path = Path(path)
    require_file(path)
    with open_text(path) as handle:
        header = next((line for line in bounded_lines(handle, path) if not is_ignorable(line)), "")
    columns = PREDICTION_COLUMNS if [f.strip() for f in header.split(",")] == list(PREDICTION_COLUMNS) \
        else OLD_PREDICTION_COLUMNS
    data = _read_table(path, columns, _finite_xy_ok, _check_finite_xy)
    return data[:, :2].copy(), data[:, 2].copy(), data[:, 3].copy()


def write_query_points(path: Path, xy: np.ndarray) -> None:
    """Write query points with header ``x,y``, atomically (for tests and examples)."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must have shape (N, 2), not {xy.shape}")
    _write_table(Path(path), QUERY_COLUMNS, (xy[:, 0], xy[:, 1]))


# --- checks: vectorised for the fast path, per row for the message ---------------------------------

def _points_ok(data: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(data[:, :3])) and np.all((data[:, 3] == 0) | (data[:, 3] == 1)))


def _check_point(values: Sequence[float], fields: Sequence[str]) -> str | None:
    for name, value, text in zip(POINTS_COLUMNS[:3], values, fields):
        if not math.isfinite(value):
            return f"{name} must be finite, found {text.strip()!r}"
    if values[3] not in (0.0, 1.0):
        return f"occupied must be 0 or 1, found {fields[3].strip()!r}"
    return None


def _finite_xy_ok(data: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(data[:, :2])))


def _check_finite_xy(values: Sequence[float], fields: Sequence[str]) -> str | None:
    for name, value, text in zip("xy", values, fields):
        if not math.isfinite(value):
            return f"{name} must be finite, found {text.strip()!r}"
    return None


# --- reading ---------------------------------------------------------------------------------------

def _read_stream(stream: IO[str], columns: tuple[str, ...], table_ok: Callable[[np.ndarray], bool],
                 row_check: RowCheck) -> np.ndarray:
    """A table from a stream read whole, once (stdin), through the same parsers as a file."""
    text = read_stream(stream, STDIN_NAME)
    return _read_table(Path(STDIN_NAME), columns, table_ok, row_check, opener=lambda: io.StringIO(text))


def _read_table(path: Path, columns: tuple[str, ...], table_ok: Callable[[np.ndarray], bool], row_check: RowCheck,
                opener: Callable[[], IO[str]] | None = None) -> np.ndarray:
    """Parse a table (``opener``: fresh handles on text that is not a file, e.g. stdin)."""
    if opener is None:
        require_file(path)
        opener = lambda: open_text(path)  # noqa: E731
    with opener() as handle:
        header_line = _read_header(handle, path, columns)
        data = _fast_parse(handle, path, header_line + 1, len(columns))
    if data is not None and table_ok(data):
        return data
    return _slow_parse(path, columns, row_check, opener)


def _read_header(handle: IO[str], path: Path, columns: tuple[str, ...]) -> int:
    expected = ",".join(columns)
    lineno = 0
    for line in bounded_lines(handle, path):
        lineno += 1
        if is_ignorable(line):
            continue
        if [f.strip() for f in line.split(",")] != list(columns):
            raise InputError(path, f"line {lineno}: header must be {expected!r}, found {line.strip()[:80]!r}")
        return lineno
    raise InputError(path, f"empty file: no header line; expected {expected!r}")


def _fast_parse(handle: IO[str], path: Path, first: int, ncols: int) -> np.ndarray | None:
    rows = (line for line in bounded_lines(handle, path, first) if not is_ignorable(line))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            data = np.loadtxt(rows, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if data.size == 0:
        return np.zeros((0, ncols))
    return data if data.shape[1] == ncols else None


def _slow_parse(path: Path, columns: tuple[str, ...], row_check: RowCheck,
                opener: Callable[[], IO[str]]) -> np.ndarray:
    """Parse line by line; raise InputError at the first bad line, else return the table."""
    rows: list[list[float]] = []
    with opener() as handle:
        header_line = _read_header(handle, path, columns)
        for lineno, line in enumerate(bounded_lines(handle, path, header_line + 1), header_line + 1):
            if is_ignorable(line):
                continue
            fields = line.rstrip("\r\n").split(",")
            if len(fields) != len(columns):
                raise InputError(path, f"line {lineno}: {len(fields)} fields, expected {len(columns)} "
                                       f"({','.join(columns)})")
            values = [_number(path, lineno, name, text) for name, text in zip(columns, fields)]
            problem = row_check(values, fields)
            if problem:
                raise InputError(path, f"line {lineno}: {problem}")
            rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, len(columns))


def _number(path: Path, lineno: int, name: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(path, f"line {lineno}: {name} is not a number: {text.strip()!r}") from None


# --- writing ---------------------------------------------------------------------------------------

def _write_table(path: Path | IO[str], columns: tuple[str, ...], data: Sequence[np.ndarray]) -> None:
    """A table to ``path`` atomically, or to an open text stream as it is computed."""
    lengths = {len(c) for c in data}
    if len(lengths) > 1:
        raise ValueError(f"columns {', '.join(columns)} have different lengths {sorted(lengths)}")
    if not isinstance(path, (str, Path)):
        _write_rows(path, columns, data)
        return
    with atomic_open(Path(path), "w", encoding="utf-8", newline="\n") as out:
        _write_rows(out, columns, data)


def _write_rows(out: IO[str], columns: tuple[str, ...], data: Sequence[np.ndarray]) -> None:
    out.write(",".join(columns) + "\n")
    for chunk in _row_chunks(data):
        out.write(chunk)


def _row_chunks(data: Sequence[np.ndarray]) -> Iterator[str]:
    """Rows as text, ``_CHUNK_ROWS`` at a time; floats as the shortest repr that reads back exactly."""
    n = len(data[0]) if data else 0
    for start in range(0, n, _CHUNK_ROWS):
        texts = [map(repr, column[start : start + _CHUNK_ROWS].tolist()) for column in data]
        yield "".join(",".join(row) + "\n" for row in zip(*texts))
