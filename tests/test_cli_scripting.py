"""The command line in scripts: '-' for stdin / stdout, --json summaries, inspect --strict, help with
defaults, abhm config, --version, shell completion, progress lines, the map's frame and thresholds."""

from __future__ import annotations

import inspect
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from abhm_cli.cli import main
from abhm_cli.config import Settings, describe_settings
from abhm_cli.formats.nav2 import read_nav2_map
from abhm_cli.progress import Progress, Ticker
from abhm_cli.publish import MapRule
from tests.conftest import FAULT_FAST, REPO


# stdout and stderr apart: click < 8.2 mixes them unless told not to
RUNNER = {"mix_stderr": False} if "mix_stderr" in inspect.signature(CliRunner).parameters else {}


def invoke(*args: object, env: dict[str, str] | None = None, input: str | None = None):
    return CliRunner(**RUNNER).invoke(main, [str(a) for a in args], env=env, input=input, catch_exceptions=False)


def test_samples_to_stdout_equal_the_file(fault_world: Path, tmp_path: Path) -> None:
    to_file = invoke("samples", fault_world, "-o", tmp_path / "s.csv")
    to_stdout = invoke("samples", fault_world, "-o", "-")
    assert to_file.exit_code == 0 and to_stdout.exit_code == 0, to_stdout.output
    assert to_stdout.stdout == (tmp_path / "s.csv").read_text()
    assert "scans read 20" in to_stdout.stderr and not (Path.cwd() / "-").exists()


def test_predict_points_from_stdin_to_stdout(fault_model: Path, tmp_path: Path) -> None:
    query = "x,y\n1.0,1.0\n2.5,2.0\n-40,-40\n"
    (tmp_path / "q.csv").write_text(query)
    piped = invoke("predict", fault_model, "--points", "-", "-o", "-", input=query)
    filed = invoke("predict", fault_model, "--points", tmp_path / "q.csv", "-o", tmp_path / "p.csv")
    assert piped.exit_code == 0 and filed.exit_code == 0, piped.output
    assert piped.stdout == (tmp_path / "p.csv").read_text()
    assert piped.stdout.splitlines()[0] == "x,y,occupancy,variance,known"
    assert "3 points, " in piped.stderr
    bad = invoke("predict", fault_model, "--points", "-", "-o", "-", input="x,y\n1,nan\n")
    assert bad.exit_code == 3 and "Error: <stdin>: line 2: y must be finite" in bad.stderr


def test_stdout_is_refused_where_it_makes_no_sense(fault_model: Path, tmp_path: Path) -> None:
    raster = invoke("predict", fault_model, "-o", "-")
    assert raster.exit_code == 2 and "needs --points" in raster.stderr
    both = invoke("predict", fault_model, "--points", "-", "-o", "-", "--json", input="x,y\n1,1\n")
    assert both.exit_code == 2 and "--json" in both.stderr


def test_json_summaries_on_stdout(fault_world: Path, fault_model: Path, tmp_path: Path) -> None:
    built = invoke("build", fault_world, "-o", tmp_path / "m", *FAULT_FAST, "--json")
    assert built.exit_code == 0, built.output
    summary = json.loads(built.stdout)
    assert summary["model"] == str(tmp_path / "m" / "model.npz") and summary["frame_id"] == "map"
    assert summary["steps"] == 20 and summary["observation"]["cells"] > 0 and "input: " in built.stderr
    predicted = invoke("predict", fault_model, "-o", tmp_path / "p" / "map", "--resolution", "0.2", "--json")
    raster = json.loads(predicted.stdout)
    assert raster["cells"]["unknown"] > 0 and raster["frame_id"] == "map" and len(raster["files"]) == 9
    assert raster == {**json.loads((tmp_path / "p" / "map_raster.json").read_text()), "model": str(fault_model),
                      "files": raster["files"]}
    points = invoke("predict", fault_model, "--points", "-", "-o", tmp_path / "q.csv", "--json", input="x,y\n1,1\n")
    assert json.loads(points.stdout)["points"] == 1
    evaluated = invoke("evaluate", fault_model, fault_world, "-o", tmp_path / "r", "--json")
    report = json.loads(evaluated.stdout)
    assert report["protocol"] == "held-out" and report["results"][0]["method"] == "ABHM"
    assert report == {**json.loads((tmp_path / "r" / "report.json").read_text()), "files": report["files"]}


def test_inspect_strict_exits_3_when_build_would_fail(fault_world: Path, tmp_path: Path) -> None:
    good = invoke("inspect", fault_world, "--strict")
    assert good.exit_code == 0 and "Map frame: map" in good.stdout
    empty = tmp_path / "empty.log"
    empty.write_text("# a CARMEN log with no laser lines\nODOM 0 0 0 0 0 0 1.0 host 1.0\n")
    lenient = invoke("inspect", empty, "--json")
    assert lenient.exit_code == 0 and json.loads(lenient.stdout)["build_ok"] is False
    strict = invoke("inspect", empty, "--strict")
    assert strict.exit_code == 3 and strict.stderr.strip() == f"Error: {empty}: build would fail: {empty}: no scans"
    assert invoke("build", empty, "-o", tmp_path / "b", *FAULT_FAST).exit_code == 3  # as inspect said


def _commands() -> list[click.Command]:
    return [main, *main.commands.values()]  # type: ignore[attr-defined]


@pytest.mark.parametrize("command", _commands(), ids=lambda c: c.name)
def test_every_option_has_help_and_shows_its_default(command: click.Command) -> None:
    ctx = click.Context(command, info_name=command.name, show_default=True)  # as the group's context settings
    for param in command.params:
        if not isinstance(param, click.Option) or param.name == "help":
            continue
        assert param.help, f"{command.name} {param.opts[0]} has no help"
        record = param.get_help_record(ctx)
        assert record is not None
        text = record[1]
        default = param.get_default(ctx)
        if not param.is_flag and default not in (None, "") and "UNSET" not in repr(default):
            assert "[default: " in text, f"{command.name} {param.opts[0]}: {text}"
        if "[setting: " in text:
            assert "default: " in text, f"{command.name} {param.opts[0]}: {text}"
    text = CliRunner(**RUNNER).invoke(main, ["--help"] if command is main else [command.name, "--help"]).stdout
    assert "Usage:" in text


def test_config_defaults_is_every_setting_and_the_example_file() -> None:
    result = invoke("config", "--defaults")
    assert result.exit_code == 0
    text = result.stdout
    assert text == describe_settings() == (REPO / "examples" / "config.yaml").read_text()
    assert Settings.from_dict(yaml.safe_load(text)) == Settings()
    for needle in ("free_thresh: 0.25", "resolution: 0.05", "frame_id: map",
                   "# predict / evaluate: p <= this reads free"):
        assert needle in text
    effective = invoke("config", env={"ABHM_MAP_FREE_THRESH": "0.2"})
    assert "free_thresh: 0.2\n" in effective.stdout


def test_version_names_the_libraries_a_bug_report_needs() -> None:
    result = subprocess.run([sys.executable, "-m", "abhm_cli", "--version"], capture_output=True, text=True)
    names = [line.split()[0] for line in result.stdout.splitlines()]
    assert result.returncode == 0 and names[:5] == ["abhm", "python", "torch", "rosbags", "numpy"]


def test_shell_completion_is_clicks() -> None:
    env = {**os.environ, "_ABHM_COMPLETE": "bash_source"}
    source = subprocess.run([sys.executable, "-m", "abhm_cli"], capture_output=True, text=True, env=env)
    assert source.returncode == 0 and "_abhm_completion" in source.stdout
    env.update(_ABHM_COMPLETE="bash_complete", COMP_WORDS="abhm pre", COMP_CWORD="1")
    words = subprocess.run([sys.executable, "-m", "abhm_cli"], capture_output=True, text=True, env=env)
    assert "plain,predict" in words.stdout


def test_progress_lines_only_on_a_terminal() -> None:
    stream = io.StringIO()
    ticker = Ticker("read", "scans", stream, enabled=True)
    ticker.update(128)
    ticker.update(5, 10, note="hm", force=True)
    ticker.close()
    text = stream.getvalue()
    assert "read 128 scans" in text and "[############------------] 5/10 scans hm" in text and text.endswith("\n")
    quiet = io.StringIO()
    Progress(10, stream=quiet).ticker("read").update(3, force=True)
    assert quiet.getvalue() == ""   # a StringIO is no terminal


def test_the_maps_frame_is_recorded_and_warned_about(fault_world: Path, tmp_path: Path) -> None:
    env = {"ABHM_INPUT_FRAME_ID": "odom"}
    built = invoke("build", fault_world, "-o", tmp_path / "m", *FAULT_FAST, env=env)
    assert built.exit_code == 0, built.output
    assert "Warning: the map is in frame 'odom', not 'map'" in built.stderr
    predicted = invoke("predict", tmp_path / "m" / "model.npz", "-o", tmp_path / "p", "--resolution", "0.5")
    assert "frame 'odom'" in predicted.stderr
    assert json.loads((tmp_path / "p_raster.json").read_text())["frame_id"] == "odom"
    bag = tmp_path / "w.bag"
    assert invoke("simulate", "-o", bag, "--width", "6", "--height", "5", "--scans", "20", "--beams", "61").exit_code == 0
    ros = invoke("build", bag, "-o", tmp_path / "r", *FAULT_FAST, "--json")
    assert json.loads(ros.stdout)["frame_id"] == "odom"   # the simulator's tf tree is odom -> base_link -> laser
    inspected = invoke("inspect", bag, "--json")
    assert json.loads(inspected.stdout)["frame_id"] == "odom"


def test_thresholds_classify_and_the_trinary_yaml_stays_nav2s(fault_model: Path, tmp_path: Path) -> None:
    result = invoke("predict", fault_model, "-o", tmp_path / "m", "--resolution", "0.1",
                    "--occupied-thresh", "0.55", "--free-thresh", "0.3")
    assert result.exit_code == 0, result.output
    meta = yaml.safe_load((tmp_path / "m_nav2.yaml").read_text())
    assert (meta["occupied_thresh"], meta["free_thresh"]) == (0.65, 0.196)
    cells, _ = read_nav2_map(tmp_path / "m_nav2.yaml")
    free, occupied = MapRule(occupied_thresh=0.55, free_thresh=0.3).classes(np.load(tmp_path / "m_occupancy.npy"))
    assert np.array_equal(cells == 0.0, free) and np.array_equal(cells == 1.0, occupied)
    assert free.any() and occupied.any() and np.isnan(cells).any()
    scale = invoke("predict", fault_model, "-o", tmp_path / "s", "--resolution", "0.1", "--nav2-mode", "scale",
                   "--free-thresh", "0.3")
    assert scale.exit_code == 0 and yaml.safe_load((tmp_path / "s_nav2.yaml").read_text())["free_thresh"] == 0.3
    bad = invoke("predict", tmp_path / "missing.npz", "-o", tmp_path / "x", "--free-thresh", "0.95")
    assert bad.exit_code == 2 and "--free-thresh (map.free_thresh) (0.95) must be below" in bad.stderr
