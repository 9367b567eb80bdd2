"""What ``abhm --version`` prints: abhm's version and those of Python and the libraries it runs on
(for bug reports), read from the installed packages' metadata without importing them."""

from __future__ import annotations

import platform
from importlib import metadata

from abhm_cli import __version__

VERSIONED = ("torch", "rosbags", "numpy", "mcap", "click", "pillow", "PyYAML", "zstandard", "lz4")


def versions() -> str:
    lines = [f"abhm {__version__}", f"python {platform.python_version()} ({platform.platform(terse=True)})"]
    for name in VERSIONED:
        try:
            lines.append(f"{name.lower()} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            lines.append(f"{name.lower()} not installed")
    return "\n".join(lines)
