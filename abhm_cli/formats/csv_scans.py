"""CSV scans: one LaserScan-like row per scan. Spec: formats/csv-scans.md.

    t,x,y,theta,angle_min,angle_increment,range_max,ranges...
    12.5,1.0,2.0,0.1,-1.5707963267948966,0.017453292519943295,30.0,1.2,1.25,nan,,inf

Beam i has angle ``angle_min + i*angle_increment`` relative to ``theta``; a range of ``nan``,
``inf`` or an empty field is a beam without a return (empty reads as ``inf``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from abhm_cli.atomic import atomic_open
from abhm_cli.errors import InputError
from abhm_cli.formats.carmen import cut_warning, fit_angle_grid, grid_angles
from abhm_cli.formats.detect import is_ignorable
from abhm_cli.input_files import bounded_lines, open_text, require_file
from abhm_cli.scan import Scan

HEADER = "t,x,y,theta,angle_min,angle_increment,range_max,ranges..."
_FIXED = ("t", "x", "y", "theta", "angle_min", "angle_increment", "range_max")


class CsvScansReader:
    """Iterate the scans of a CSV scans file; ``lines_ignored`` counts comment and blank lines."""

    def __init__(self, path: Path) -> None:
        self.path = require_file(Path(path))
        self.lines_ignored: Counter[str] = Counter()
        self.scans_read = 0
        self.warnings: list[str] = []

    def __iter__(self) -> Iterator[Scan]:
        self.lines_ignored.clear()
        self.scans_read = 0
        self.warnings = []
        header_seen = False
        with open_text(self.path) as handle:
            for lineno, line in enumerate(bounded_lines(handle, self.path), 1):
                if is_ignorable(line):
                    self.lines_ignored["blank" if not line.strip() else "comment"] += 1
                    continue
                complete = line.endswith("\n")
                line = line.rstrip("\r\n")
                if not header_seen:
                    self._check_header(line, lineno)
                    header_seen = True
                    continue
                try:
                    scan = self._row(line, lineno)
                except InputError as exc:
                    if complete:
                        raise
                    self.warnings.append(cut_warning(self.path, lineno, exc.message))  # a cut last line
                    return
                self.scans_read += 1
                yield scan
        if not header_seen:
            raise InputError(self.path, f"no header line; expected {HEADER!r}")

    def _check_header(self, line: str, lineno: int) -> None:
        if line.strip() != HEADER:
            raise InputError(self.path, f"line {lineno}: header must be {HEADER!r}, found {line.strip()[:80]!r}")

    def _row(self, line: str, lineno: int) -> Scan:
        fields = line.split(",")
        if len(fields) < len(_FIXED) + 1:
            raise InputError(
                self.path, f"line {lineno}: {len(fields)} fields; a scan needs the 7 fixed fields and at least 1 range"
            )
        fixed = [self._number(value, name, lineno) for name, value in zip(_FIXED, fields)]
        t, x, y, theta, angle_min, increment, range_max = fixed
        if not all(math.isfinite(v) for v in fixed[:6]):
            raise InputError(self.path, f"line {lineno}: t, x, y, theta, angle_min and angle_increment must be finite")
        if not range_max > 0:
            raise InputError(self.path, f"line {lineno}: range_max must be positive (inf when unknown), "
                                        f"found {fields[6]!r}")
        ranges = self._ranges(fields[len(_FIXED):], lineno)
        angles = grid_angles(angle_min, increment, ranges.shape[0])
        return Scan(self.scans_read, t, x, y, theta, angles, ranges, range_max, self.path.name)

    def _number(self, value: str, name: str, lineno: int) -> float:
        try:
            return float(value)
        except ValueError:
            raise InputError(self.path, f"line {lineno}: {name} is not a number: {value!r}") from None

    def _ranges(self, values: list[str], lineno: int) -> np.ndarray:
        # Empty fields (no return) read as inf; float() accepts surrounding spaces.
        try:
            return np.array([v if v.strip() else "inf" for v in values], dtype=np.float64)
        except ValueError:
            for i, value in enumerate(values):
                if value.strip():
                    self._number(value, f"range {i + 1} (field {len(_FIXED) + i + 1})", lineno)
            raise


def read_csv_scans(path: Path) -> Iterator[Scan]:
    """Stream the scans of a CSV scans file (see ``CsvScansReader`` for counts)."""
    return iter(CsvScansReader(path))


def write_csv_scans(path: Path, scans: Iterable[Scan]) -> int:
    """Write ``scans`` as CSV scans, atomically; return the number written.

    Beams must be evenly spaced (angle_min + i*angle_increment, written exactly) and each scan needs
    at least one beam. Floats are written as the shortest text that reads back to the same float64.
    """
    count = 0
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as out:
        out.write(HEADER + "\n")
        for scan in scans:
            out.write(_row_text(scan))
            count += 1
    return count


def _row_text(scan: Scan) -> str:
    if scan.ranges.shape[0] == 0:
        raise ValueError(f"scan {scan.index}: no beams; a CSV scans row needs at least one range")
    try:
        angle_min, increment = fit_angle_grid(scan.angles)
    except ValueError as exc:
        raise ValueError(f"scan {scan.index}: {exc}; CSV scans need angle_min + i*angle_increment") from None
    fixed = (scan.t, scan.x, scan.y, scan.theta, angle_min, increment, scan.max_range)
    return ",".join([*(repr(float(v)) for v in fixed), *map(repr, scan.ranges.tolist())]) + "\n"
