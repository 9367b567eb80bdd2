"""The README's layout section names every module of the package, each under its own folder."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "abhm_cli"


def _layout_paths() -> set[str]:
    readme = (REPO / "README.md").read_text()
    block = readme.split("## Layout\n", 1)[1].split("```\n", 2)[1]
    stack: list[tuple[int, str]] = []
    paths = set()
    for line in block.splitlines():
        match = re.match(r"( *)(\S+)", line)
        if not match or not re.fullmatch(r"[\w.]+/?", match.group(2)):
            continue
        indent, name = len(match.group(1)), match.group(2)
        while stack and stack[-1][0] >= indent:
            stack.pop()
        if not stack and name != "abhm_cli/":
            continue  # the repository's other folders
        path = "/".join([folder for _, folder in stack] + [name.rstrip("/")])
        if name.endswith("/"):
            stack.append((indent, name.rstrip("/")))
        elif "." in name:
            paths.add(path)
    return paths


def _package_files() -> set[str]:
    files = [p for p in PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts
             and (p.suffix == ".py" or p.name == "py.typed")]
    # empty __init__.py files only mark a package
    return {p.relative_to(REPO).as_posix() for p in files if not (p.name == "__init__.py" and not p.read_text())}


def test_the_readme_layout_lists_every_module() -> None:
    listed, present = _layout_paths(), _package_files()
    assert present - listed == set(), "modules missing from the README's layout"
    assert listed - present == set(), "modules in the README's layout that do not exist"
