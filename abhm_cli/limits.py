"""Memory budget: estimate before allocating, refuse what would not fit with a message saying what to change.

The budget is the memory this process may use: the smaller of the memory the kernel reports as
available (``MemAvailable``), the cgroup limit of a container (``memory.max``), what the process's
resource limits leave (``ulimit -v``, RLIMIT_AS, less the address space already mapped; RLIMIT_DATA,
less the data already allocated: what a batch scheduler sets) and the user's ``ABHM_MEMORY_LIMIT``
(bytes, or with a K / M / G / T suffix, e.g. ``4G``). Nothing here depends on the machine happening
to have enough RAM: callers estimate the bytes a step will hold and call ``require_memory`` before
allocating.
"""

from __future__ import annotations

import os
import re
import resource
from pathlib import Path

from abhm_cli.errors import AbhmError, UsageError

MEMORY_LIMIT_ENV = "ABHM_MEMORY_LIMIT"
_SUFFIXES = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text: str) -> int:
    """``4G`` -> 4 * 2**30; plain numbers are bytes. Raises ValueError for anything else."""
    match = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]+)?)\s*([KMGT]?)i?B?\s*", text, flags=re.IGNORECASE)
    if not match:
        raise ValueError(f"{text!r} is not a size (e.g. 4G, 512M, 1000000)")
    value = float(match.group(1)) * _SUFFIXES[match.group(2).upper()]
    if value <= 0:
        raise ValueError(f"{text!r} must be positive")
    return int(value)


def format_bytes(count: float) -> str:
    for unit, scale in (("TB", 1 << 40), ("GB", 1 << 30), ("MB", 1 << 20), ("kB", 1 << 10)):
        if count >= scale:
            return f"{count / scale:.1f} {unit}"
    return f"{int(count)} B"


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_limit() -> int | None:
    for path in (Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory/memory.limit_in_bytes")):
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < (1 << 60):
            return int(text)
    return None


def _status_bytes(field: str) -> int | None:
    """A size this process has, from /proc/self/status (``VmSize``, ``VmData``), in bytes."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _rlimits_left() -> list[tuple[int, str]]:
    """What the soft RLIMIT_AS and RLIMIT_DATA leave this process: the limit less what is already
    mapped (VmSize) or allocated (VmData); none where no limit is set."""
    left = []
    limits = ((resource.RLIMIT_AS, "VmSize", "ulimit -v"), (resource.RLIMIT_DATA, "VmData", "ulimit -d"))
    for limit, used, name in limits:
        try:
            soft = resource.getrlimit(limit)[0]
        except (ValueError, OSError):
            continue
        if soft != resource.RLIM_INFINITY and soft >= 0:
            left.append((max(0, soft - (_status_bytes(used) or 0)), name))
    return left


def _physical() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _budget() -> tuple[int, str]:
    """The budget and what sets it (see the module docstring)."""
    candidates = [(v, "free RAM") for v in (_meminfo_available(),) if v]
    candidates += [(v, "the container's memory limit") for v in (_cgroup_limit(),) if v]
    if not candidates:
        physical = _physical()
        candidates = [(physical // 2 if physical else 4 << 30, "half the RAM")]
    candidates += _rlimits_left()
    override = os.environ.get(MEMORY_LIMIT_ENV)
    if override:
        try:
            candidates.append((parse_bytes(override), MEMORY_LIMIT_ENV))
        except ValueError as exc:
            raise UsageError(MEMORY_LIMIT_ENV, str(exc)) from None
    return min(candidates, key=lambda c: c[0])


def memory_budget() -> int:
    """Bytes this process may allocate now (see the module docstring)."""
    return _budget()[0]


def require_memory(need: float, what: str, advice: str, *, path: str | Path | None = None,
                   error: type[AbhmError] = UsageError) -> None:
    """Raise ``error`` (a one-line message naming ``what``, the memory it needs, the budget and
    ``advice``) when ``need`` bytes exceed the budget."""
    budget, source = _budget()
    if need > budget:
        raise error(path, f"{what} would need {format_bytes(need)}, more than the {format_bytes(budget)} "
                          f"available ({source}); {advice}")
