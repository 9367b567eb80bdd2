"""A memory limit so low that torch cannot load (``ulimit -v``, RLIMIT_AS): one line naming the limit
and exit 1, never ``internal error: ImportError`` or an abort; commands that do not load torch
(inspect, config) still work under it."""

from __future__ import annotations

import resource
from pathlib import Path

import pytest

from abhm_cli import pipeline
from tests.faults import child, error_line, invoke, listing

pytestmark = pytest.mark.slow
LIMIT_KB = 500_000  # ulimit -v 500000


def low_limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_KB * 1024, resource.RLIM_INFINITY))


@pytest.mark.parametrize("command", ["build", "predict", "evaluate", "simulate", "samples"])
def test_an_address_space_too_small_for_torch_is_one_line(fault_world: Path, fault_model: Path, tmp_path: Path,
                                                          command: str) -> None:
    out = tmp_path / "out"
    args = {"build": ["build", fault_world, "-o", out], "predict": ["predict", fault_model, "-o", out / "map"],
            "evaluate": ["evaluate", fault_model, fault_world, "-o", out], "simulate": ["simulate", "-o", out / "w.log"],
            "samples": ["samples", fault_world, "-o", out / "s.csv"]}[command]
    proc = child(*args, preexec_fn=low_limit)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    assert stderr.strip().splitlines() == [
        "Error: cannot load torch: the address-space limit (ulimit -v) of 488 MB is too low: torch needs at least "
        "640 MB, a small map about 1 GB; raise it (ulimit -v unlimited)"]
    assert listing(tmp_path) == []


def test_inspect_and_config_need_no_torch(fault_world: Path) -> None:
    for args in (["inspect", fault_world], ["config", "--defaults"]):
        proc = child(*args, preexec_fn=low_limit)
        out, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr
        assert out


def test_a_library_that_cannot_be_mapped_is_one_line(fault_world: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """What the loader raises when a limit above the floor is still too low for one library."""
    def unloadable(*args: object, **kwargs: object) -> None:
        raise ImportError("libXau-154567c4.so.6.0.0: failed to map segment from shared object")

    monkeypatch.setattr(pipeline, "build", unloadable)
    result = invoke("build", fault_world, "-o", tmp_path / "out")
    assert result.exit_code == 1
    assert error_line(result).startswith("Error: cannot load a native library (libXau-154567c4.so.6.0.0: failed to "
                                         "map segment from shared object): ")


def test_torch_s_allocator_failing_is_out_of_memory(fault_world: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    def allocator(*args: object, **kwargs: object) -> None:
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: "
                           "you tried to allocate 1134208 bytes. Error code 12 (Cannot allocate memory)")

    monkeypatch.setattr(pipeline, "build", allocator)
    result = invoke("build", fault_world, "-o", tmp_path / "out")
    assert result.exit_code == 1
    assert error_line(result).startswith("Error: out of memory (set ABHM_MEMORY_LIMIT to what this machine can spare")
