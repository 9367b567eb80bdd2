"""Writing ROS logs: atomic, for every container."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from abhm_cli.ros import CONTAINERS, write_ros_log
from abhm_cli.scan import Scan
from tests.ros.helpers import MAX, NAMES, make_scans, read


def test_atomic_writers_leave_nothing_behind(tmp_path: Path) -> None:
    bad = [Scan(0, 1.0, 0, 0, 0, np.array([0.0, 0.1, 0.5]), np.ones(3), MAX)]  # uneven angles
    for container in CONTAINERS:
        with pytest.raises(ValueError, match="evenly spaced"):
            write_ros_log(tmp_path / NAMES[container], bad, container=container)
    assert list(tmp_path.iterdir()) == []
    write_ros_log(tmp_path / "d", make_scans(3), container="ros2-mcap")
    write_ros_log(tmp_path / "d", make_scans(5), container="ros2-mcap")  # replaces the directory
    assert len(read(tmp_path / "d")[0]) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
