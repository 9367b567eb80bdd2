"""SIGTERM and SIGHUP, as batch schedulers, containers and service managers stop a job (Slurm
preemption, `docker stop`, Kubernetes, systemd) and a closed terminal does: handled exactly as a
Ctrl-C is, in every command, at seeded random moments.

A stopped command exits 128 + the signal (143 SIGTERM, 129 SIGHUP, 130 SIGINT), never by the
signal, with Ctrl-C's message; what it leaves is nothing, a whole set of outputs, or an unfinished
build that ``--resume`` completes with exactly the model an uninterrupted build makes (a tiled build:
its finished tiles, reused)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pty
import random
import re
import select
import signal
import subprocess
import termios
import time
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.config import resolve_settings
from abhm_cli.distributed import Engine
from abhm_cli.formats.checkpoint import load_checkpoint
from abhm_cli.tiled_build import build_tiled
from tests.faults import ABHM, child, error_line, invoke, listing
from tests.test_faults_kills import BUILD_FILES, LONG, PREDICT_FILES, ours, posterior, reference  # noqa: F401
from tests.test_tiled_build import CLI_FLAGS, FLAGS, _posterior, built, cluster, log  # noqa: F401

pytestmark = pytest.mark.slow
HOLDOUT = ["--holdout", "blocks:0.2:5"]
STOPPED = re.compile(r"Interrupted at step (\d+); checkpoint (.+)\. Continue with --resume\.")
EARLY = re.compile(r"Interrupted(; .+ holds the last checkpoint| before the first checkpoint)\. "
                   r"Continue with --resume\.")


def default_signals() -> None:
    """In the child: SIGINT, SIGTERM and SIGHUP at their default, whatever the test runner ignores."""
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


def started(proc: subprocess.Popen) -> subprocess.Popen:
    """Wait until abhm catches SIGTERM: its signal policy is installed (abhm_cli.__main__, before the
    command line's imports). Only Python's own start-up comes before: the seeded moments count from
    here, so that a slow machine does not turn them into moments before abhm has started."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                if line.startswith("SigCgt:") and int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1:
                    return proc
        time.sleep(0.002)
    raise AssertionError("abhm never installed its signal handlers")


def start(*args: object) -> subprocess.Popen:
    return started(child(*args, preexec_fn=default_signals))


def stop_message(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    return stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_in_training_stops_at_the_step_with_ctrl_c_s_message_and_checkpoint(
        fault_world: Path, tmp_path: Path, reference: dict[str, np.ndarray], sig: signal.Signals) -> None:
    out = tmp_path / "out"
    proc = start("build", fault_world, "-o", out, *LONG, *HOLDOUT)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    while line and not line.startswith("train: 400 steps"):  # written once 20 steps are timed
        line = proc.stderr.readline()
    assert line, "training never started"
    proc.send_signal(sig)
    _, rest = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, rest
    match = STOPPED.fullmatch(stop_message(rest))
    assert match and match.group(2) == str(out / "checkpoint.npz"), rest
    step = int(match.group(1))
    assert 20 <= step < 400
    assert int(np.asarray(load_checkpoint(out / "checkpoint.npz")["step"])) == step
    assert ours(out) == ["build.json", "checkpoint.npz", "config.yaml"]
    result = invoke("build", fault_world, "-o", out, "--resume")
    assert result.exit_code == 0, result.output
    assert f"(resumed from step {step})" in result.output
    assert listing(out) == BUILD_FILES
    for name, value in reference.items():
        np.testing.assert_array_equal(posterior(out / "model.npz")[name], value, err_msg=name)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_as_soon_as_abhm_catches_it_is_one_line(fault_world: Path, tmp_path: Path,
                                                        sig: signal.Signals) -> None:
    """The policy is installed before the command line's imports: a signal during them (or while
    click parses) is the same one line and exit code, and nothing is made."""
    out = tmp_path / "out"
    proc = start("build", fault_world, "-o", out, *LONG)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, stderr
    assert stderr.strip().splitlines() == ["Error: interrupted"], stderr
    assert not out.exists()


def test_a_build_started_with_sighup_ignored_keeps_it_ignored(fault_world: Path, tmp_path: Path) -> None:
    """``nohup abhm build ... &``: a closed terminal must not stop it."""
    def nohup() -> None:
        default_signals()
        signal.signal(signal.SIGHUP, signal.SIG_IGN)

    out = tmp_path / "out"
    proc = child("build", fault_world, "-o", out, *LONG, *HOLDOUT, preexec_fn=nohup)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    while line and not line.startswith("train: 400 steps"):
        line = proc.stderr.readline()
    proc.send_signal(signal.SIGHUP)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert listing(out) == BUILD_FILES


# (signals sent, 0.05 s apart): one SIGTERM or SIGHUP, two quick SIGTERMs, a SIGHUP then a Ctrl-C.
BUILD_CASES = [("SIGTERM",), ("SIGTERM",), ("SIGHUP",), ("SIGHUP",), ("SIGTERM", "SIGTERM"), ("SIGHUP", "SIGINT")]


@pytest.mark.parametrize("round_", range(len(BUILD_CASES)), ids=lambda r: "+".join(BUILD_CASES[r]) + f"-{r}")
def test_a_build_stopped_at_a_random_moment_is_completed_by_the_obvious_next_command(
        fault_world: Path, tmp_path: Path, reference: dict[str, np.ndarray], round_: int) -> None:
    rng = random.Random(2400 + round_)
    signals = [signal.Signals[name] for name in BUILD_CASES[round_]]
    out = tmp_path / "out"
    args = ["build", fault_world, "-o", out, *LONG, *HOLDOUT]
    proc = start(*args)
    time.sleep(rng.uniform(0.0, 4.5))
    for number, sig in enumerate(signals):
        if number:
            time.sleep(0.05)
        proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode in (128 + signals[0], 0), stderr  # 0: the signal came after the work was done
    if proc.returncode:
        message = stop_message(stderr)
        assert message == "Error: interrupted" or STOPPED.fullmatch(message) or EARLY.fullmatch(message), stderr
    left = ours(out)
    if "model.npz" in left:  # finished before the signal: a whole model
        assert left == BUILD_FILES
        result = None
    elif "config.yaml" in left:  # an unfinished build: --resume completes it, bit-exact
        assert set(left) <= set(BUILD_FILES) and {"build.json", "config.yaml"} <= set(left), left
        again = invoke(*args)
        assert again.exit_code == 2 and "--resume" in error_line(again)
        result = invoke("build", fault_world, "-o", out, "--resume")
    else:  # stopped before anything was written: no directory, and --resume says nothing was started
        assert not out.exists(), listing(out)
        nothing = invoke("build", fault_world, "-o", out, "--resume")
        assert nothing.exit_code == 2
        assert error_line(nothing) == (f"Error: {out}: no build to resume (none was started here, or it was "
                                       "stopped before it wrote anything); run the build without --resume")
        assert not out.exists()
        result = invoke(*args)
    if result is not None:
        assert result.exit_code == 0, result.output
    assert listing(out) == BUILD_FILES  # temporaries and the lock cleared
    for name, value in reference.items():
        np.testing.assert_array_equal(posterior(out / "model.npz")[name], value, err_msg=name)


def test_resume_where_nothing_was_started_says_so(fault_world: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    for out in (empty, tmp_path / "missing"):
        result = invoke("build", fault_world, "-o", out, "--resume")
        assert result.exit_code == 2
        assert error_line(result) == (f"Error: {out}: no build to resume (none was started here, or it was "
                                      "stopped before it wrote anything); run the build without --resume")
    assert listing(tmp_path) == ["empty"]


def _terminal_closed(args: list[object], after: float) -> int:
    """Run abhm on a terminal of its own (its controlling tty, so its bar is drawn) and close the
    terminal ``after`` seconds into training: the kernel sends SIGHUP, and every later write to the
    terminal fails (EIO)."""
    master, slave = pty.openpty()

    def on_the_terminal() -> None:
        default_signals()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    proc = subprocess.Popen([*ABHM, *map(str, args)], stdin=slave, stdout=slave, stderr=slave,
                            start_new_session=True, preexec_fn=on_the_terminal)
    os.close(slave)
    shown, deadline = b"", None
    while proc.poll() is None and (deadline is None or time.monotonic() < deadline):
        if select.select([master], [], [], 0.05)[0]:  # read, so that the bar never blocks
            try:
                shown += os.read(master, 65536)
            except OSError:
                break
        if deadline is None and b"train [" in shown:
            deadline = time.monotonic() + after
    os.close(master)
    return proc.wait(timeout=120)


@pytest.mark.parametrize("round_", [0, 1])
def test_a_build_whose_terminal_closes_keeps_its_checkpoint(fault_world: Path, tmp_path: Path,
                                                            reference: dict[str, np.ndarray], round_: int) -> None:
    rng = random.Random(2450 + round_)
    out = tmp_path / "out"
    code = _terminal_closed(["build", fault_world, "-o", out, *LONG, *HOLDOUT], rng.uniform(0.0, 2.0))
    assert code in (129, 0)
    left = ours(out)
    assert left == BUILD_FILES or {"build.json", "checkpoint.npz", "config.yaml"} <= set(left), left
    if "model.npz" not in left:
        result = invoke("build", fault_world, "-o", out, "--resume")
        assert result.exit_code == 0, result.output
    assert listing(out) == BUILD_FILES
    for name, value in reference.items():
        np.testing.assert_array_equal(posterior(out / "model.npz")[name], value, err_msg=name)


# -- predict, evaluate, simulate: every output or none --------------------------------------------
COMMANDS = {
    "predict": (lambda model, world, out: ["predict", model, "-o", out / "map", "--resolution", "0.004"],
                lambda model, world, out: ["predict", model, "-o", out / "map", "--resolution", "0.05", "--force"],
                PREDICT_FILES),
    "evaluate": (lambda model, world, out: ["evaluate", model, world, "-o", out, "--baselines", "ogm,hm",
                                            "--map-resolution", "0.01"],
                 lambda model, world, out: ["evaluate", model, world, "-o", out, "--no-map-metrics", "--force"],
                 ["report.json", "report.md", "roc.png"]),
    "simulate": (lambda model, world, out: ["simulate", "-o", out / "w.log", "--scans", "1200"],
                 lambda model, world, out: ["simulate", "-o", out / "w.log", "--scans", "20", "--force"],
                 ["w.log", "w_truth.npz", "w_truth.png"]),
}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_command_stopped_at_a_random_moment_leaves_all_its_outputs_or_none(
        fault_model: Path, fault_world: Path, tmp_path: Path, command: str, sig: signal.Signals) -> None:
    rng = random.Random(f"{command}-{sig.name}")
    stopped, again, files = COMMANDS[command]
    out = tmp_path / "out"
    proc = start(*stopped(fault_model, fault_world, out))
    time.sleep(rng.uniform(0.3, 4.5))
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode in (128 + sig, 0), stderr
    if proc.returncode:
        assert stop_message(stderr) == "Error: interrupted", stderr
    assert ours(out) in ([], files), listing(out)
    result = invoke(*again(fault_model, fault_world, out))
    assert result.exit_code == 0, result.output
    assert listing(out) == files  # no temporary or lock of the stopped run is left


# -- a tiled build on its embedded LocalCluster --------------------------------------------------
@pytest.mark.parametrize("target, sig", [("group", signal.SIGTERM), ("client", signal.SIGHUP)],
                         ids=["SIGTERM-group", "SIGHUP-client"])
def test_a_tiled_build_stopped_at_a_random_moment_keeps_its_finished_tiles(
        log: Path, built: Path, cluster: Engine, tmp_path: Path, target: str, sig: signal.Signals) -> None:
    """``group``: the signal to abhm and its LocalCluster's worker processes (Slurm, systemd);
    ``client``: to abhm only (``docker stop``, ``kill``). Seeded moments after the first tile."""
    rng = random.Random(f"tiled-{target}-{sig.name}")
    out = tmp_path / "out"
    manifest = out / "tiles" / "manifest.json"
    proc = subprocess.Popen([*ABHM, "build", str(log), "-o", str(out), *CLI_FLAGS], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=default_signals)
    try:
        deadline = time.monotonic() + 120
        done: dict[str, object] = {}
        while not done and time.monotonic() < deadline and proc.poll() is None:
            try:
                done = json.loads(manifest.read_text())["done"]
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.02)
        assert done, "no tile was ever finished"
        time.sleep(rng.uniform(0.0, 1.5))
        if target == "group":
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # whatever of its cluster is left
        proc.wait(timeout=30)
    assert proc.returncode in (128 + sig, 0), stderr
    if proc.returncode:
        state = json.loads(manifest.read_text())
        finished = set(state["done"])
        assert stderr.strip().splitlines()[-1] == (f"Error: {manifest}: interrupted with {len(finished)} of "
                                                   f"{len(state['tiles'])} tiles done; continue with --resume"), stderr
        assert not (out / "model.npz").exists()
        assert all((out / "tiles" / "results" / f"{k}.npz").is_file() for k in finished)
        settings = resolve_settings(None, FLAGS, base=resolve_settings(None, {}).to_dict())
        result = build_tiled([log], out, settings, resume=True, progress=False, client=cluster.client)
        assert result.reused == len(finished) and result.trained == len(state["tiles"]) - len(finished)
    reference, model = _posterior(built / "model.npz"), _posterior(out / "model.npz")
    assert model.keys() == reference.keys()
    assert all(np.array_equal(model[k], reference[k]) for k in model)
