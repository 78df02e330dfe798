"""The package's layers: every import, lazy ones inside functions included, points down, and no module
imports itself through others (no circle, inside a package either).

    p2v             the p2v application: may import everything
    synthetic_fmri  the generator: encoding only
    features        extraction, stimuli, egomotion: encoding only
    encoding        study format, ridge, statistics, reports: nothing of ours above it

(docs/DESIGN.md, "Layers"). Read from each file's syntax tree, so an import
inside a function counts as much as one at the top.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("p2v", "encoding", "features", "synthetic_fmri")


def layer(module: str) -> str:
    """``p2v``, ``features``, ``synthetic_fmri`` or ``encoding``: the top-level package."""
    return module.split(".")[0]


#: Which layers a layer may import (itself included).
ALLOWED = {
    "encoding": {"encoding"},
    "features": {"encoding", "features"},
    "synthetic_fmri": {"encoding", "synthetic_fmri"},
    "p2v": {"encoding", "features", "synthetic_fmri", "p2v"},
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
        elif is_package and isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_LAZY" for t in node.targets):
            # a package's lazy exports (name -> its module), imported on first use: imports all the same
            found += [(node.lineno, f"{module}.{v.value}") for v in node.value.values]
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
    assert len(files) > 50 and any(p.parts[-2:] == ("p2v", "cli.py") for p in files)
    bad = [v for p in files for v in violations(module_name(p), p.read_text(), p.name == "__init__.py")]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


@pytest.mark.parametrize("module, source", [
    # a lazy upward import inside a function, as encoding/pipeline.py had before the move
    ("encoding.report.roi_table", "def f():\n    from features.store import open_store\n"),
    # the application, imported by a library
    ("encoding.ridge.estimator", "import p2v.pipeline\n"),
    ("features.egomotion.natural", "def f():\n    import synthetic_fmri.generator\n"),
    ("synthetic_fmri.generator", "from features.stimuli import generate_stimuli\n"),
])
def test_the_check_catches_an_upward_import(module, source):
    assert len(violations(module, source)) == 1


def test_the_check_allows_downward_and_own_imports():
    source = ("from encoding.study import Study\nfrom . import networks\nfrom .budgets import Budget\n"
              "def f():\n    from features.convnet import load_convnet\n")
    assert violations("features.egomotion.run", source) == []
    assert violations("p2v.cli", "from synthetic_fmri.generator import PRESETS\n") == []


def test_no_library_imports_the_application():
    assert len(violations("encoding.viz.flatmaps", "def f():\n    from p2v.figures import write_figures\n")) == 1
    assert len(violations("features.store", "import p2v.cli\n")) == 1


# ---------------------------------------------------------------- circles


def import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (lazy ones included), from ``{module: (source, is_package)}``.

    ``from package import name`` counts as importing ``package.name`` when that is a module of ours,
    else ``package`` itself; a package's ``__init__`` is a module like the others.
    """
    graph = {}
    for module, (source, is_package) in sources.items():
        targets = set()
        for _, target in imported_modules(module, source, is_package):
            while target not in sources and "." in target:  # "from a.b import name": name is no module
                target = target.rsplit(".", 1)[0]
            if target in sources and target != module:
                targets.add(target)
        graph[module] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of imports (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def our_sources() -> dict[str, tuple[str, bool]]:
    return {module_name(p): (p.read_text(), p.name == "__init__.py") for p in our_files()}


def test_no_import_circle():
    cycle = find_cycle(import_graph(our_sources()))
    assert cycle is None, "an import circle: " + " -> ".join(cycle)


def test_the_cycle_check_catches_an_added_circle():
    sources = our_sources()
    assert find_cycle(import_graph(sources)) is None
    # the circle the flatmap pieces had before the colours had a module of their own: the volume views use the
    # colours, and the colours would import the volume views
    source, is_package = sources["encoding.viz.colours"]
    sources["encoding.viz.colours"] = (source + "\ndef f():\n    from .volume_views import write_brain_figures\n",
                                       is_package)
    cycle = find_cycle(import_graph(sources))
    assert cycle is not None and {"encoding.viz.colours", "encoding.viz.volume_views"} <= set(cycle)


def test_a_lazy_export_counts_as_an_import():
    source = '_LAZY = {"load_convnet": "convnet"}\n'
    assert imported_modules("features", source, is_package=True) == [(1, "features.convnet")]


def test_the_cycle_check_sees_a_package_import_of_a_module():
    graph = import_graph({"p2v.x": ("from p2v.x import b\n", True), "p2v.x.b": ("from . import c\n", False),
                          "p2v.x.c": ("def f():\n    import p2v.x.b\n", False)})
    assert find_cycle(graph) == ["p2v.x.b", "p2v.x.c", "p2v.x.b"]
