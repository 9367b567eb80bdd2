"""Memory budget: estimate before allocating, refuse what would not fit with a message saying what to change.

The budget is the memory this process may use: the smaller of the memory the kernel reports as
available (``MemAvailable``), the cgroup limit of a container (``memory.max``) and the user's
``ABHM_MEMORY_LIMIT`` (bytes, or with a K / M / G / T suffix, e.g. ``4G``). Nothing here depends on
the machine happening to have enough RAM: callers estimate the bytes a step will hold and call
``require_memory`` before allocating.
"""

from __future__ import annotations

import os
import re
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


def _physical() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def memory_budget() -> int:
    """Bytes this process may allocate now (see the module docstring)."""
    candidates = [v for v in (_meminfo_available(), _cgroup_limit()) if v]
    if not candidates:
        physical = _physical()
        candidates = [physical // 2] if physical else [4 << 30]
    budget = min(candidates)
    override = os.environ.get(MEMORY_LIMIT_ENV)
    if override:
        try:
            budget = min(budget, parse_bytes(override))
        except ValueError as exc:
            raise UsageError(MEMORY_LIMIT_ENV, str(exc)) from None
    return budget


def require_memory(need: float, what: str, advice: str, *, path: str | Path | None = None,
                   error: type[AbhmError] = UsageError) -> None:
    """Raise ``error`` (a one-line message naming ``what``, the memory it needs, the budget and
    ``advice``) when ``need`` bytes exceed the budget."""
    budget = memory_budget()
    if need > budget:
        raise error(path, f"{what} would need {format_bytes(need)}, more than the {format_bytes(budget)} "
                          f"available ({MEMORY_LIMIT_ENV} or free RAM); {advice}")
