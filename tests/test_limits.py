from __future__ import annotations

import pytest

from abhm_cli.errors import InputError, UsageError
from abhm_cli.limits import format_bytes, memory_budget, parse_bytes, require_memory


def test_parse_bytes() -> None:
    assert parse_bytes("4G") == 4 << 30
    assert parse_bytes("512m") == 512 << 20
    assert parse_bytes("1000") == 1000
    assert parse_bytes("1.5GiB") == int(1.5 * (1 << 30))
    for bad in ("", "abc", "-1G", "0", "4X"):
        with pytest.raises(ValueError):
            parse_bytes(bad)


def test_budget_follows_the_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ABHM_MEMORY_LIMIT", "100M")
    assert memory_budget() == 100 << 20
    monkeypatch.setenv("ABHM_MEMORY_LIMIT", "lots")
    with pytest.raises(UsageError, match="ABHM_MEMORY_LIMIT"):
        memory_budget()


def test_require_memory_names_need_budget_and_advice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ABHM_MEMORY_LIMIT", "1M")
    require_memory(1000, "a small thing", "nothing to change")
    with pytest.raises(InputError) as info:
        require_memory(3 << 30, "the hinge table", "use a coarser --hinge-spacing", path="x.log", error=InputError)
    line = info.value.line()
    assert line.startswith("x.log: the hinge table would need 3.0 GB")
    assert "1.0 MB" in line and "coarser --hinge-spacing" in line
    assert format_bytes(512) == "512 B"
