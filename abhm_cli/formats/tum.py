"""TUM trajectories: ``timestamp tx ty tz qx qy qz qw``, one pose per line. Spec: formats/tum.md.

The format of the TUM RGB-D benchmark, as evo reads and writes it: fields separated by spaces,
lines starting with ``#`` are comments. abhm reads one as the poses of a frame (``--poses``) and
writes the poses a build used (``DIR/poses.tum``).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from abhm_cli.errors import InputError
from abhm_cli.input_files import bounded_lines, file_size, open_text, require_file
from abhm_cli.limits import require_memory

COLUMNS = "timestamp tx ty tz qx qy qz qw"
UNIT_TOLERANCE = 0.01  # |q| further than this from 1 is not a rotation (columns in another order?)


@dataclass
class Trajectory:
    """Poses of one frame, sorted by ``stamps`` (s, strictly increasing); quaternions x y z w, unit."""

    path: Path
    stamps: np.ndarray        # (N,)
    translations: np.ndarray  # (N, 3)
    quaternions: np.ndarray   # (N, 4)

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def start(self) -> float:
        return float(self.stamps[0])

    @property
    def end(self) -> float:
        return float(self.stamps[-1])


def read_tum(path: Path) -> Trajectory:
    """Read a TUM file (any order of lines; sorted here). Malformed content raises InputError naming
    the line: a row without exactly 8 numbers, a non-finite value, a quaternion that is not of unit
    length, a timestamp that repeats, or no pose at all."""
    path = require_file(Path(path))
    size = file_size(path)
    require_memory(size * 2, f"the trajectory {path.name}", "give a shorter trajectory", path=path, error=InputError)
    values = array("d")
    lines: list[int] = []
    with open_text(path) as handle:
        try:
            for lineno, line in enumerate(bounded_lines(handle, path), 1):
                text = line.strip()
                if not text or text.startswith("#"):
                    continue
                values.extend(_row(path, text, lineno))
                lines.append(lineno)
        except OSError as exc:
            raise InputError.from_os_error(path, exc) from None
    if not lines:
        raise InputError(path, f"no poses: expected lines of '{COLUMNS}'")
    rows = np.frombuffer(values, dtype=np.float64).reshape(-1, 8)
    order = np.argsort(rows[:, 0], kind="stable")
    rows = rows[order]
    repeated = np.flatnonzero(rows[1:, 0] == rows[:-1, 0])
    if repeated.size:
        first, second = sorted((lines[order[repeated[0]]], lines[order[repeated[0] + 1]]))
        raise InputError(path, f"line {second}: timestamp {float(rows[repeated[0], 0])!r} repeats line {first}; "
                               "a trajectory has one pose per time")
    quats = rows[:, 4:8] / np.linalg.norm(rows[:, 4:8], axis=1, keepdims=True)
    return Trajectory(path, rows[:, 0].copy(), rows[:, 1:4].copy(), quats)


def _row(path: Path, text: str, lineno: int) -> list[float]:
    fields = text.split()
    if len(fields) != 8:
        raise InputError(path, f"line {lineno}: {len(fields)} fields; a TUM pose is the 8 fields '{COLUMNS}'")
    try:
        row = [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not _is_number(f))
        raise InputError(path, f"line {lineno}: {bad[:40]!r} is not a number ('{COLUMNS}')") from None
    if not all(math.isfinite(v) for v in row):
        raise InputError(path, f"line {lineno}: every field must be a finite number")
    norm = math.sqrt(sum(v * v for v in row[4:8]))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise InputError(path, f"line {lineno}: the quaternion qx qy qz qw has length {norm:.4g}, not 1 "
                               f"(TUM order: '{COLUMNS}', w last)")
    return row


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def write_tum(handle: IO[str], stamps: np.ndarray, translations: np.ndarray, quaternions: np.ndarray,
              comments: Iterable[str] = ()) -> None:
    """Write poses as TUM lines (``comments`` first, each as a ``#`` line), as evo reads them:
    single spaces, no trailing delimiter; the timestamp to the nanosecond, the rest exactly."""
    for comment in comments:
        handle.write(f"# {comment}\n")
    for t, p, q in zip(stamps.tolist(), translations.tolist(), quaternions.tolist()):
        handle.write(f"{t:.9f} {p[0]!r} {p[1]!r} {p[2]!r} {q[0]!r} {q[1]!r} {q[2]!r} {q[3]!r}\n")
