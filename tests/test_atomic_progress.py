from __future__ import annotations

import io
import os
import stat

import pytest

from abhm_cli.atomic import atomic_open, check_writable
from abhm_cli.errors import OutputExistsError
from abhm_cli.progress import Progress


def test_atomic_open_replaces_only_on_success(tmp_path) -> None:
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as handle:
            handle.write("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary file left
    with atomic_open(target) as handle:
        handle.write("new")
    assert target.read_text() == "new"


def test_atomic_output_has_umask_permissions(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        with atomic_open(tmp_path / "f") as handle:
            handle.write("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f").stat().st_mode) == 0o644


def test_check_writable(tmp_path) -> None:
    path = tmp_path / "x"
    check_writable(path, force=False)
    path.write_text("")
    with pytest.raises(OutputExistsError, match="--force"):
        check_writable(path, force=False)
    check_writable(path, force=True)


def test_progress_draws_only_when_enabled() -> None:
    stream = io.StringIO()
    Progress(100, stream=stream).update(10, -0.5, 4096, force=True)  # StringIO is not a terminal
    assert stream.getvalue() == ""
    bar = Progress(100, stream=stream, enabled=True)
    bar.update(50, -0.25, 4096, force=True)
    bar.close()
    text = stream.getvalue()
    assert "50/100" in text and "ELBO/pt -0.2500" in text and "pts/s" in text and "ETA" in text


def test_an_interrupted_command_in_process_leaves_the_sigint_handler_as_it_was() -> None:
    import signal

    from abhm_cli import interrupts

    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with interrupts.installed():
            interrupts._dispatch()  # what a Ctrl-C does
    assert signal.getsignal(signal.SIGINT) is before
    fired = []
    with interrupts.installed(), interrupts.soft(lambda: fired.append(1)):
        interrupts._dispatch()  # the next command's first Ctrl-C is soft again
    assert fired == [1]


def test_without_a_terminal_progress_estimates_the_run_once() -> None:
    import io

    from abhm_cli.progress import ESTIMATE_AFTER, Progress

    stream = io.StringIO()
    progress = Progress(1000, stream=stream, enabled=False)
    progress.begin(0)
    for step in range(1, 3 * ESTIMATE_AFTER):
        progress.update(step, -0.5, 4096)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train: 1000 steps of 4096 points, about ")
    assert f"timed over the first {ESTIMATE_AFTER})" in lines[0]
