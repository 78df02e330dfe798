"""The declared public API: every package of ours has an ``__all__``, the names in it are exactly the list in
``tests/public_api.txt`` (a name that appears or disappears fails here until the list says so), each resolves,
and no private (underscore) name is imported from another module: a module's ``_name`` is its own, free to
change; what another module needs is public in its module (scikit-learn 0.22's convention).
"""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("encoding", "features", "synthetic_fmri", "p2v")
API_FILE = Path(__file__).with_name("public_api.txt")


def our_packages() -> list[str]:
    """Every package (a folder with ``__init__.py``) of ours, dotted."""
    found = []
    for top in PACKAGES:
        for init in sorted((ROOT / top).rglob("__init__.py")):
            found.append(".".join(init.parent.relative_to(ROOT).parts))
    return found


def declared_all(package: str) -> list[str] | None:
    """The ``__all__`` a package's ``__init__.py`` assigns, read from its syntax tree (no import needed)."""
    path = ROOT / Path(*package.split(".")) / "__init__.py"
    for node in ast.parse(path.read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return list(ast.literal_eval(node.value))
    return None


def read_api_file(text: str) -> dict[str, list[str]]:
    """``package: name name ...`` lines (``#`` comments, blank lines and continuation lines allowed)."""
    api: dict[str, list[str]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        if not raw.startswith((" ", "\t")):
            current, _, rest = line.partition(":")
            api[current.strip()] = rest.split()
        else:
            api[current] += line.split()
    return api


def private_imports(module: str, source: str, is_package: bool) -> list[str]:
    """``from <one of our modules> import _name`` in ``source`` (relative imports resolved), as messages."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = module.split(".")
            base = base[: len(base) - node.level + (1 if is_package else 0)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        ours = target.split(".")[0] in PACKAGES or (ROOT / "tests" / f"{target}.py").is_file()
        for alias in node.names:
            if ours and alias.name.startswith("_") and not alias.name.startswith("__"):
                found.append(f"{module}:{node.lineno} imports {alias.name} from {target}")
    return found


def module_of(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "tests":  # tests import each other by file name (rootdir on sys.path)
        parts = parts[1:]
    is_package = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_package else parts), is_package


def test_every_package_declares_its_api():
    packages = our_packages()
    assert "encoding.ridge" in packages and "p2v" in packages
    missing = [p for p in packages if declared_all(p) is None]
    assert not missing, "packages without __all__: " + ", ".join(missing)


def test_the_public_api_is_the_list():
    listed = read_api_file(API_FILE.read_text())
    declared = {p: sorted(declared_all(p) or []) for p in our_packages()}
    changes = []
    for package in sorted(set(listed) | set(declared)):
        added = sorted(set(declared.get(package, [])) - set(listed.get(package, [])))
        removed = sorted(set(listed.get(package, [])) - set(declared.get(package, [])))
        changes += [f"{package}: + {n} (in __all__, not in tests/public_api.txt)" for n in added]
        changes += [f"{package}: - {n} (in tests/public_api.txt, not in __all__)" for n in removed]
    assert not changes, "the public API changed:\n" + "\n".join(changes)


@pytest.mark.parametrize("package", our_packages())
def test_every_public_name_resolves(package):
    module = importlib.import_module(package)
    missing = [n for n in declared_all(package) or [] if not hasattr(module, n)]
    assert not missing, f"{package}.__all__ names what it does not have: {missing}"


def test_the_api_check_sees_a_change():
    listed = read_api_file("encoding.ridge: RidgeCV BandedRidgeCV\n  kfold_splits  # continued\n")
    assert listed == {"encoding.ridge": ["RidgeCV", "BandedRidgeCV", "kfold_splits"]}


def test_no_private_name_is_imported_across_modules():
    files = [p for d in (*PACKAGES, "tests", "bench") for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 100
    bad = [v for p in files for v in private_imports(*module_of(p)[:1], p.read_text(), module_of(p)[1])]
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def test_the_private_check_catches_one():
    assert private_imports("encoding.page.analysis_page", "def f():\n    from encoding.base.strict_json import _x\n",
                           False) == ["encoding.page.analysis_page:2 imports _x from encoding.base.strict_json"]
    assert private_imports("encoding.ridge.banded", "from .kernels import _to_torch, cross_kernel\n", False) == [
        "encoding.ridge.banded:1 imports _to_torch from encoding.ridge.kernels"]
    assert private_imports("encoding.ridge.banded", "from numpy import _x\nfrom __future__ import annotations\n",
                           False) == []


def test_a_long_file_says_why_at_its_top():
    """One concept per file: past 450 lines a module's docstring says, in a line of its own, why it is one."""
    long = []
    for top in PACKAGES:
        for path in sorted((ROOT / top).rglob("*.py")):
            text = path.read_text()
            if text.count("\n") > 450:
                doc = ast.get_docstring(ast.parse(text)) or ""
                if not any(line.startswith("Over ") and " lines: " in line for line in doc.splitlines()):
                    long.append(f"{path.relative_to(ROOT)} ({text.count(chr(10))} lines)")
    assert not long, "files over 450 lines without an 'Over N lines: why' line in their docstring:\n" + "\n".join(long)


def test_the_encoding_top_level_holds_only_the_formats_and_stats():
    """``encoding/`` is rooms by job: its top level keeps the study and fit formats (and the surface study's),
    the statistics and ``__init__``; everything else lives in a subpackage that says what it holds."""
    modules = sorted(p.name for p in (ROOT / "encoding").glob("*.py"))
    subpackages = sorted(p.parent.name for p in (ROOT / "encoding").glob("*/__init__.py"))
    assert len(modules) - 1 <= 8, modules  # besides __init__.py
    assert {"base", "io", "model", "page", "reliability", "report", "ridge", "viz"} <= set(subpackages)
