"""The package's layers: every import, lazy ones inside functions included, points down.

    encoding.jobs        the p2v application: may import everything
    synthetic_fmri       the generator: encoding (libraries) only
    features             extraction, stimuli, egomotion: encoding (libraries) only
    encoding (the rest)  study format, ridge, statistics, reports: nothing of ours above it

(docs/DESIGN.md, "Layers"). Read from each file's syntax tree, so an import
inside a function counts as much as one at the top.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("encoding", "features", "synthetic_fmri")


def layer(module: str) -> str:
    """``jobs``, ``features``, ``synthetic_fmri`` or ``encoding`` (the library part)."""
    if module == "encoding.jobs" or module.startswith("encoding.jobs."):
        return "jobs"
    return module.split(".")[0]


#: Which layers a layer may import (itself included).
ALLOWED = {
    "encoding": {"encoding"},
    "features": {"encoding", "features"},
    "synthetic_fmri": {"encoding", "synthetic_fmri"},
    "jobs": {"encoding", "features", "synthetic_fmri", "jobs"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(module: str, source: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module) of every import of one of our packages in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
                if node.module is None:  # "from . import x": x is a module of that package
                    found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
                    continue
            else:
                target = node.module
            found.append((node.lineno, target))
    return [(line, m) for line, m in found if m.split(".")[0] in PACKAGES]


def violations(module: str, source: str, is_package: bool = False) -> list[str]:
    own = layer(module)
    return [f"{module}:{line} imports {target} ({own} may not import {layer(target)})"
            for line, target in imported_modules(module, source, is_package)
            if layer(target) not in ALLOWED[own]]


def our_files() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def test_every_import_points_down():
    files = our_files()
    assert len(files) > 50 and any(p.parts[-2:] == ("jobs", "cli.py") for p in files)
    bad = [v for p in files for v in violations(module_name(p), p.read_text(), p.name == "__init__.py")]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


@pytest.mark.parametrize("module, source", [
    # a lazy upward import inside a function, as encoding/pipeline.py had before the move
    ("encoding.report", "def f():\n    from features.store import open_store\n"),
    # a relative import that climbs into the application layer
    ("encoding.ridge.estimator", "from ..jobs import pipeline\n"),
    ("features.egomotion.natural", "def f():\n    import synthetic_fmri.generator\n"),
    ("synthetic_fmri.generator", "from features.stimuli import generate_stimuli\n"),
])
def test_the_check_catches_an_upward_import(module, source):
    assert len(violations(module, source)) == 1


def test_the_check_allows_downward_and_own_imports():
    source = ("from encoding.study import Study\nfrom . import networks\nfrom .budgets import Budget\n"
              "def f():\n    from features.convnet import load_convnet\n")
    assert violations("features.egomotion.run", source) == []
    assert violations("encoding.jobs.cli", "from synthetic_fmri.generator import PRESETS\n") == []
