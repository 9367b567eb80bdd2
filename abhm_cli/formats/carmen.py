"""CARMEN logs: read FLASER and ROBOTLASER1 lines as scans; write either kind.

Spec: formats/carmen.md. Lines are streamed; every line that is not a scan (ODOM, PARAM, NEFF,
comments, blank lines, ...) is ignored and counted in ``CarmenReader.lines_ignored``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from abhm_cli.atomic import atomic_open
from abhm_cli.config import InputSettings
from abhm_cli.errors import InputError
from abhm_cli.input_files import bounded_lines, open_text, require_file
from abhm_cli.scan import Scan

FLASER = "FLASER"
ROBOTLASER1 = "ROBOTLASER1"
WRITE_KINDS = (FLASER, ROBOTLASER1)
FLASER_CONVENTIONS = ("auto", "ramos-ott", "inclusive")

# Fields around the ranges: FLASER n [r] x y theta odom_x odom_y odom_theta ipc_ts host logger_ts
_FLASER_TAIL = 9
# ROBOTLASER1 type start fov res max_range accuracy remission_mode n [r] n_rem [rem] + 14 fields
_RL1_HEAD = 9
_RL1_TAIL = 14
# A grid fit is exact to this many radians, else the beams are not evenly spaced.
ANGLE_GRID_TOLERANCE = 1e-6
_HOST = "abhm"


def flaser_angles(n: int, convention: str = "auto", fov_deg: float = 180.0) -> np.ndarray:
    """Beam angles (relative to the laser heading) for an FLASER line of ``n`` ranges.

    ``ramos-ott``: ``-fov/2 + i*fov/n`` (the Intel benchmark convention); ``inclusive``:
    ``n`` angles spread over ``[-fov/2, +fov/2]``; ``auto``: ramos-ott for even ``n``, inclusive
    for odd ``n`` (181 or 361 beams cover the full field of view, both ends included).
    """
    if convention not in FLASER_CONVENTIONS:
        raise ValueError(f"FLASER angle convention must be one of {', '.join(FLASER_CONVENTIONS)}, not {convention!r}")
    if convention == "auto":
        convention = "ramos-ott" if n % 2 == 0 else "inclusive"
    fov = math.radians(fov_deg)
    if convention == "ramos-ott":
        return -fov / 2 + np.arange(n, dtype=np.float64) * (fov / n) if n else np.zeros(0)
    if n == 1:
        return np.zeros(1)
    return np.linspace(-fov / 2, fov / 2, n)


def grid_angles(start: float, step: float, n: int) -> np.ndarray:
    """``start + i*step`` for i < n, computed the one way every reader here computes it."""
    return start + np.arange(n, dtype=np.float64) * step


def fit_angle_grid(angles: np.ndarray) -> tuple[float, float]:
    """``(start, step)`` such that ``grid_angles(start, step, n)`` reproduces ``angles``.

    Exact (bit for bit) for angles that were made as ``start + i*step``; raises ValueError when the
    beams are not evenly spaced to within ``ANGLE_GRID_TOLERANCE`` radians.
    """
    angles = np.asarray(angles, dtype=np.float64)
    n = angles.shape[0]
    if n == 0:
        return 0.0, 0.0
    start = float(angles[0])
    if n == 1:
        return start, 0.0
    estimate = float((angles[-1] - angles[0]) / (n - 1))
    candidates = {estimate, float(angles[1] - angles[0])}
    up = down = estimate
    for _ in range(8):  # the exact step is usually within a few ulps of the estimate
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
        candidates.update((up, down))
    errors = {step: float(np.max(np.abs(grid_angles(start, step, n) - angles))) for step in candidates}
    step = min(errors, key=lambda s: (errors[s], abs(s - estimate)))
    if not errors[step] <= ANGLE_GRID_TOLERANCE:
        raise ValueError(f"beam angles are not evenly spaced (off by up to {errors[step]:.3g} rad)")
    return start, step


class CarmenReader:
    """Iterate the scans of a CARMEN log; afterwards ``lines_ignored`` says what was skipped.

    ``lines_ignored`` maps a message type (``ODOM``, ``PARAM``, ...) to its count, with ``comment``
    for ``#`` lines, ``blank`` for empty ones and ``other`` for lines that are not CARMEN messages.
    """

    def __init__(self, path: Path, settings: InputSettings | None = None) -> None:
        self.path = require_file(Path(path))
        self.settings = settings or InputSettings()
        if self.settings.flaser_angles not in FLASER_CONVENTIONS:
            raise ValueError(f"unknown FLASER angle convention {self.settings.flaser_angles!r}")
        self.lines_ignored: Counter[str] = Counter()
        self.scans_read = 0
        self.warnings: list[str] = []
        self._flaser_cache: dict[int, np.ndarray] = {}

    def __iter__(self) -> Iterator[Scan]:
        self.lines_ignored.clear()
        self.scans_read = 0
        self.warnings = []
        with open_text(self.path) as handle:
            for lineno, line in enumerate(bounded_lines(handle, self.path), 1):
                tokens = line.split()
                kind = tokens[0] if tokens else ""
                try:
                    if kind == FLASER:
                        scan = self._flaser(tokens, lineno)
                    elif kind == ROBOTLASER1:
                        scan = self._robotlaser1(tokens, lineno)
                    else:
                        self.lines_ignored[_ignored_key(kind)] += 1
                        continue
                except InputError as exc:
                    if line.endswith("\n"):
                        raise
                    # The last line, without its newline: the log was cut (a copy or a recording
                    # that stopped), as a cut bag is. Read to the cut, as the ROS readers do.
                    self.warnings.append(cut_warning(self.path, lineno, exc.message))
                    return
                self.scans_read += 1
                yield scan

    def _flaser(self, tokens: list[str], lineno: int) -> Scan:
        self._expect_at_least(tokens, 2 + _FLASER_TAIL, FLASER, lineno)
        n = self._count(tokens, 1, "beam count", lineno)
        self._expect_fields(tokens, 2 + n + _FLASER_TAIL, f"{FLASER} with {n} ranges", lineno)
        ranges = self._numbers(tokens, 2, 2 + n, "range", lineno)
        x, y, theta = self._finite(tokens, 2 + n, 3, "laser pose", lineno)
        (t,) = self._finite(tokens, 2 + n + 6, 1, "ipc_timestamp", lineno)
        angles = self._flaser_cache.get(n)
        if angles is None:
            angles = flaser_angles(n, self.settings.flaser_angles, self.settings.flaser_fov_deg)
            self._flaser_cache[n] = angles
        return Scan(self.scans_read, t, x, y, theta, angles.copy(), ranges, math.inf, self.path.name)

    def _robotlaser1(self, tokens: list[str], lineno: int) -> Scan:
        self._expect_at_least(tokens, _RL1_HEAD + 1 + _RL1_TAIL, ROBOTLASER1, lineno)
        n = self._count(tokens, _RL1_HEAD - 1, "beam count", lineno)
        self._expect_at_least(tokens, _RL1_HEAD + n + 1 + _RL1_TAIL, f"{ROBOTLASER1} with {n} ranges", lineno)
        n_rem = self._count(tokens, _RL1_HEAD + n, "remission count", lineno)
        needed = _RL1_HEAD + n + 1 + n_rem + _RL1_TAIL
        self._expect_fields(tokens, needed, f"{ROBOTLASER1} with {n} ranges and {n_rem} remissions", lineno)
        start, _fov, step, max_range = self._numbers(tokens, 2, 6, "laser configuration", lineno).tolist()
        if not (math.isfinite(start) and math.isfinite(step)) or math.isnan(max_range):
            raise InputError(self.path, f"line {lineno}: start_angle and resolution must be finite, max_range a number")
        ranges = self._numbers(tokens, _RL1_HEAD, _RL1_HEAD + n, "range", lineno)
        tail = _RL1_HEAD + n + 1 + n_rem
        x, y, theta = self._finite(tokens, tail, 3, "laser pose", lineno)
        (t,) = self._finite(tokens, tail + 11, 1, "ipc_timestamp", lineno)
        return Scan(self.scans_read, t, x, y, theta, grid_angles(start, step, n), ranges, max_range, self.path.name)

    def _count(self, tokens: list[str], at: int, what: str, lineno: int) -> int:
        try:
            value = int(tokens[at])
        except (IndexError, ValueError):
            found = repr(tokens[at]) if at < len(tokens) else "nothing"
            raise InputError(self.path,
                             f"line {lineno}: {tokens[0]} {what} must be an integer, found {found}") from None
        if value < 0:
            raise InputError(self.path, f"line {lineno}: {tokens[0]} {what} is negative ({value})")
        return value

    def _expect_at_least(self, tokens: list[str], needed: int, what: str, lineno: int) -> None:
        if len(tokens) < needed:
            raise InputError(self.path, f"line {lineno}: {what} needs at least {needed} fields, found {len(tokens)}")

    def _expect_fields(self, tokens: list[str], needed: int, what: str, lineno: int) -> None:
        if len(tokens) != needed:
            raise InputError(self.path, f"line {lineno}: {what} needs {needed} fields, found {len(tokens)}")

    def _numbers(self, tokens: list[str], start: int, stop: int, what: str, lineno: int) -> np.ndarray:
        try:
            return np.array(tokens[start:stop], dtype=np.float64)
        except ValueError:
            for offset, token in enumerate(tokens[start:stop]):
                try:
                    float(token)
                except ValueError:
                    raise InputError(
                        self.path, f"line {lineno}: {what} (field {start + offset + 1}) is not a number: {token!r}"
                    ) from None
            raise

    def _finite(self, tokens: list[str], start: int, count: int, what: str, lineno: int) -> list[float]:
        values = self._numbers(tokens, start, start + count, what, lineno)
        if not np.all(np.isfinite(values)):
            raise InputError(self.path, f"line {lineno}: {what} is not finite: {' '.join(tokens[start:start + count])}")
        return values.tolist()


def cut_warning(path: Path, lineno: int, problem: str) -> str:
    """The warning of a text log whose last line was cut short (shared by the text readers)."""
    return (f"{path}: ends in the middle of line {lineno} (the file was cut short?); read up to the cut, "
            f"line {lineno} ignored ({problem})")


def read_carmen(path: Path, settings: InputSettings | None = None) -> Iterator[Scan]:
    """Stream the FLASER and ROBOTLASER1 scans of a CARMEN log (see ``CarmenReader`` for counts)."""
    return iter(CarmenReader(path, settings))


def write_carmen(path: Path, scans: Iterable[Scan], *, kind: str = ROBOTLASER1) -> int:
    """Write ``scans`` as a CARMEN log of ``kind`` lines, atomically; return the number written.

    ``ROBOTLASER1`` keeps the beam angles (start_angle + i*resolution, written exactly; beams must be
    evenly spaced) and max_range. ``FLASER`` has no angle fields: the angles are lost and a reader
    rebuilds them from its FLASER convention; max_range is lost too. Floats are written as the
    shortest text that reads back to the same float64 (``nan``/``inf`` as such).
    """
    kind = kind.upper()
    if kind not in WRITE_KINDS:
        raise ValueError(f"CARMEN kind must be one of {', '.join(WRITE_KINDS)}, not {kind!r}")
    format_line = _robotlaser1_line if kind == ROBOTLASER1 else _flaser_line
    count = 0
    with atomic_open(path, "w", encoding="utf-8") as out:
        out.write(f"# CARMEN Logfile\n# written by abhm: one {kind} line per scan\n")
        for scan in scans:
            out.write(format_line(scan))
            count += 1
    return count


def _text(values: Iterable[float]) -> list[str]:
    """Shortest repr that reads back to the same float64."""
    return [repr(float(v)) for v in values]


def _flaser_line(scan: Scan) -> str:
    pose = _text((scan.x, scan.y, scan.theta))
    t = repr(float(scan.t))
    ranges = list(map(repr, scan.ranges.tolist()))
    return " ".join([FLASER, str(len(ranges)), *ranges, *pose, *pose, t, _HOST, t]) + "\n"


def _robotlaser1_line(scan: Scan) -> str:
    try:
        start, step = fit_angle_grid(scan.angles)
    except ValueError as exc:
        raise ValueError(f"scan {scan.index}: {exc}; {ROBOTLASER1} needs start_angle + i*resolution") from None
    ranges = list(map(repr, scan.ranges.tolist()))
    n = len(ranges)
    # fov is written as the span from the first to the last beam; readers use start + i*resolution.
    config = _text((start, max(n - 1, 0) * step, step, scan.max_range))
    pose = _text((scan.x, scan.y, scan.theta))
    t = repr(float(scan.t))
    # type 0, accuracy 0, remission_mode 0, no remissions, robot pose = laser pose, tv rv fwd side turn 0
    fields = [ROBOTLASER1, "0", *config, "0.0", "0", str(n), *ranges, "0", *pose, *pose, *["0.0"] * 5, t, _HOST, t]
    return " ".join(fields) + "\n"


def _ignored_key(kind: str) -> str:
    if not kind:
        return "blank"
    if kind.startswith("#"):
        return "comment"
    return kind if kind.isupper() and kind.replace("_", "").replace("-", "").isalnum() else "other"
