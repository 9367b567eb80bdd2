"""The wheel itself, as someone who is not us installs it: built from the source tree, installed into
a fresh venv with its declared dependencies, then the README's quickstart run with the installed
console script and the Python API (small sizes, so the test stays quick: about 30 s).

torch comes from whatever the package index (or a local wheel) offers for ``torch==2.13.0``, without
compiling its .py files; the other dependencies as the wheel declares them. A machine that can build
no wheel (no setuptools) or reach no package index skips with the reason; anything else that fails
is a failure.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.wheel

OFFLINE = ("Failed to establish a new connection", "Network is unreachable", "Temporary failure in name resolution",
           "No matching distribution found for torch", "ProxyError", "Could not fetch URL")


def run(*command: object, cwd: Path | None = None, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in command], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


def test_the_wheel_installs_into_a_fresh_venv_and_runs_the_quickstart(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    built = run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", dist, REPO)
    if built.returncode != 0 and "No module named" in built.stderr and "setuptools" in built.stderr:
        pytest.skip(f"cannot build a wheel here: setuptools is missing ({built.stderr.strip().splitlines()[-1]})")
    assert built.returncode == 0, built.stderr
    assert "SetuptoolsDeprecationWarning" not in built.stdout + built.stderr
    wheel, = dist.glob("abhm-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        metadata = archive.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "abhm_cli/api.py" in names and "abhm_cli/py.typed" in names and "abhm_cli/observation.py" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert not any(n.startswith(("examples/", "tests/", "benchmarks/")) for n in names)
    assert "License-Expression: MIT" in metadata
    for requirement in ("torch", "rosbags", "mcap", "numpy", "zstandard", "lz4"):
        assert f"Requires-Dist: {requirement}" in metadata, requirement

    venv = tmp_path / "venv"
    assert run(sys.executable, "-m", "venv", "--without-pip", venv).returncode == 0
    python, abhm = venv / "bin" / "python", venv / "bin" / "abhm"
    install = [sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-compile"]
    for what in ("torch==2.13.0", str(wheel)):
        done = run(*install, what)
        if done.returncode != 0 and any(text in done.stderr for text in OFFLINE):
            pytest.skip(f"cannot install {what} into a fresh venv (no package index reachable): "
                        f"{done.stderr.strip().splitlines()[-1]}")
        assert done.returncode == 0, done.stderr

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    work = tmp_path / "work"
    work.mkdir()
    quickstart = [
        ("simulate", "-o", "run.log", "--width", "8", "--height", "6", "--scans", "40"),
        ("build", "run.log", "-o", "maps/run", "--holdout", "blocks:0.1:10", "--iterations", "30",
         "--hinge-spacing", "1.0", "--batch-size", "512"),
        ("predict", "maps/run/model.npz", "-o", "maps/run/map", "--resolution", "0.1"),
        ("evaluate", "maps/run/model.npz", "run.log", "-o", "maps/run/report", "--baselines", "ogm"),
    ]
    for args in quickstart:
        result = run(abhm, *args, cwd=work, env=env)
        assert result.returncode == 0, f"abhm {' '.join(args)}: {result.stderr}"
    assert (work / "maps/run/map_nav2.pgm").exists() and (work / "maps/run/report/report.json").exists()
    version = run(abhm, "--version", env=env)
    assert version.stdout.splitlines()[0] == "abhm 0.1.0" and "torch 2.13.0" in version.stdout
    assert "free_thresh: 0.25" in run(abhm, "config", "--defaults", env=env).stdout
    api = run(python, "-c", "import abhm_cli, sys; m = abhm_cli.load_model('maps/run/model.npz'); "
                            "p, v = m.predict([[2.0, 2.0]]); print(abhm_cli.__file__, p.shape)", cwd=work, env=env)
    assert api.returncode == 0, api.stderr
    assert str(venv) in api.stdout and "(1,)" in api.stdout   # the installed package, not the source tree
