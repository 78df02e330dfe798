"""The dataset imports' refusals as a user meets them: ``p2v`` exits 2 with one line, and writes nothing."""
from __future__ import annotations

from pathlib import Path


def assert_refused(words: list[str], folder: Path, expect: str, capsys) -> None:
    """``p2v`` with ``words`` exits 2, its one line on stderr holds ``expect``; ``folder`` gains nothing."""
    from p2v.cli import main

    before = sorted(p.name for p in folder.iterdir())
    assert main(words) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and expect in err and err.startswith("p2v import: error: "), err
    assert sorted(p.name for p in folder.iterdir()) == before  # not even a temporary sibling left


def with_defaults(words: list[str], defaults: dict[str, list[str]]) -> list[str]:
    """``words`` after the ``defaults`` (option -> values) that ``words`` does not give itself."""
    given = {w for w in words if w.startswith("--")}
    return [w for option, values in defaults.items() if option not in given for w in (option, *values)] + words


def forbid_reading(monkeypatch, module, name: str, what: str) -> None:
    """``module.name`` fails the test when called: every refusal must come before the first ``what`` is read."""

    def read(*args, **kwargs):
        raise AssertionError(f"a {what} was read before the tree was checked")

    monkeypatch.setattr(module, name, read)
