"""TUM trajectories (formats/tum.md): reading as evo writes them, the errors, writing as evo reads them."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.formats.tum import read_tum, write_tum


def evo_read(text: str) -> np.ndarray:
    """What evo's file_interface.read_tum_trajectory_file does: csv rows split on single spaces,
    lines starting with '#' dropped, exactly 8 floats a row; its trajectory check wants strictly
    ascending stamps."""
    rows = list(csv.reader((line for line in io.StringIO(text) if not line.startswith("#")), delimiter=" "))
    assert rows and all(len(r) == 8 for r in rows)
    mat = np.array(rows).astype(float)
    assert np.all(np.diff(mat[:, 0]) > 0)
    return mat


def test_reads_what_evo_writes(tmp_path: Path) -> None:
    # np.savetxt(..., delimiter=" ") is how evo writes a TUM file: '%.18e' fields
    mat = np.array([[1.5, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                    [0.5, 0.0, 0.0, 0.1, 0.0, 0.0, np.sin(0.25), np.cos(0.25)]])
    path = tmp_path / "evo.tum"
    np.savetxt(path, mat, delimiter=" ")
    with open(path, "r+") as f:  # comments and blank lines anywhere, tabs too
        text = f.read()
        f.seek(0)
        f.write("# timestamp tx ty tz qx qy qz qw\n\n" + text.replace(" ", "\t", 1) + "   \n")
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.stamps, [0.5, 1.5])  # sorted
    np.testing.assert_allclose(traj.translations, [[0, 0, 0.1], [1, 2, 0]])
    np.testing.assert_allclose(traj.quaternions[0], [0, 0, np.sin(0.25), np.cos(0.25)])
    assert (len(traj), traj.start, traj.end) == (2, 0.5, 1.5)


@pytest.mark.parametrize("text,message", [
    ("", "no poses: expected lines of 'timestamp tx ty tz qx qy qz qw'"),
    ("# only a comment\n", "no poses"),
    ("1 2 3 4 5 6 7\n", "line 1: 7 fields; a TUM pose is the 8 fields"),
    ("1,0,0,0,0,0,0,1\n", "line 1: 1 fields"),
    ("1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", "line 2: 'x' is not a number"),
    ("1 0 0 nan 0 0 0 1\n", "line 1: every field must be a finite number"),
    ("1 0 0 0 0 0 0 2\n", "line 1: the quaternion qx qy qz qw has length 2, not 1"),
    ("1 0 0 0 0 0 0 0\n", "has length 0, not 1"),
    ("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n", "line 3: timestamp 2.0 repeats line 1"),
])
def test_malformed_trajectories(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_tum(path)
    assert info.value.path == str(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_tum(tmp_path / "nope.tum")


def test_written_file_reads_back_and_evo_accepts_it(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    stamps = 1741395031.0 + np.cumsum(rng.uniform(0.05, 0.2, 50))
    xyz = rng.normal(size=(50, 3))
    quats = rng.normal(size=(50, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    handle = io.StringIO()
    write_tum(handle, stamps, xyz, quats, ["made by a test", "timestamp tx ty tz qx qy qz qw"])
    text = handle.getvalue()
    assert text.startswith("# made by a test\n# timestamp") and "  " not in text and " \n" not in text
    mat = evo_read(text)
    np.testing.assert_allclose(mat[:, 0], stamps, atol=1e-9)
    np.testing.assert_array_equal(mat[:, 1:4], xyz)
    (tmp_path / "t.tum").write_text(text)
    back = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(back.quaternions, quats, atol=1e-15)
