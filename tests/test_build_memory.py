"""One bad value must not take the machine down: stray coordinates, tiny spacings and bounding-box
placements are refused with what to change, or cost a warning, before anything large is allocated
(issue 8, the build's share)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.conftest import FAULT_FAST
from tests.faults import error_line, invoke, listing


def points_csv(path: Path, extra: list[tuple[float, float, int]] = ()) -> Path:
    """A small labelled-points log: a wall at x = 2 and free space before it, plus ``extra`` rows."""
    rng = np.random.default_rng(0)
    rows = ["t,x,y,occupied"]
    for i in range(400):
        y = rng.uniform(0, 3)
        rows.append(f"{i // 20},{2.0 + rng.normal(0, 0.02):.4f},{y:.4f},1")
        rows.append(f"{i // 20},{rng.uniform(0, 1.8):.4f},{y:.4f},0")
    rows += [f"99,{x},{y},{o}" for x, y, o in extra]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_a_stray_point_costs_a_hinge_and_a_warning_not_a_bounding_box(tmp_path: Path) -> None:
    log = points_csv(tmp_path / "p.csv", [(10_000.0, 10_000.0, 1)])
    result = invoke("build", log, "-o", tmp_path / "m", *FAULT_FAST, env={"ABHM_MEMORY_LIMIT": "300M"})
    assert result.exit_code == 0, result.output
    assert "samples lie far from all others" in result.stderr and "(1e+04, 1e+04)" in result.stderr


def test_coordinates_far_from_any_local_frame_are_bad_input(tmp_path: Path) -> None:
    log = points_csv(tmp_path / "p.csv", [(1e300, 5.0, 1)])
    result = invoke("build", log, "-o", tmp_path / "m", *FAULT_FAST)
    assert result.exit_code == 3
    line = error_line(result)
    assert line.startswith(f"Error: {log}: samples reach (1e+300, 5)") and "local origin" in line
    assert not (tmp_path / "m").exists()


def test_a_bounding_box_placement_that_would_not_fit_is_refused_before_allocating(tmp_path: Path) -> None:
    log = points_csv(tmp_path / "p.csv")
    result = invoke("build", log, "-o", tmp_path / "m", *FAULT_FAST, "--placement", "grid", "--hinge-spacing", "0.001",
                    env={"ABHM_MEMORY_LIMIT": "1G"})
    assert result.exit_code == 2
    line = error_line(result)
    assert line.startswith("Error: a grid placement over the ") and "model.placement data" in line
    assert not (tmp_path / "m").exists()


def test_a_tiny_hinge_spacing_is_refused_with_what_to_change(fault_world: Path, tmp_path: Path) -> None:
    # 1 mm cells (the finest spacing) over a box of 240 m^2: millions of swept cells, refused from the estimate
    config = tmp_path / "c.yaml"
    config.write_text("model:\n  bounds_margin: 5\n")
    result = invoke("build", fault_world, "-o", tmp_path / "m", *FAULT_FAST, "--hinge-spacing", "0.001",
                    "--config", config, env={"ABHM_MEMORY_LIMIT": "64M"})
    assert result.exit_code == 2, result.output
    line = error_line(result)
    assert line.startswith("Error: finding the cells the beams swept at model.hinge_spacing 0.001 m")
    assert "coarser model.hinge_spacing" in line and listing(tmp_path) == ["c.yaml"]


def test_free_samples_beyond_one_a_millimetre_are_a_usage_error(tmp_path: Path) -> None:
    result = invoke("samples", points_csv(tmp_path / "p.csv"), "-o", tmp_path / "s.csv", "--free-per-metre", "1e9")
    assert result.exit_code == 2 and "--free-per-metre" in error_line(result) and "<= 1000" in error_line(result)
