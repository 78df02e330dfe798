"""docs/DESIGN.md's package tree against the files: every module and subpackage listed once, nothing listed that
is not there.

The tree is the first fenced block under the heading "## The package tree". Each line is a name and its one-line
description; two spaces of indentation per level; a name ending in ``/`` is a package (a folder holding Python
files), one ending in ``.py`` a module. ``__init__.py`` files are not listed: the package's line describes them.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "DESIGN.md"
HEADING = "## The package tree"
PACKAGES = ("encoding", "features", "synthetic_fmri", "p2v")

ENTRY = re.compile(r"^(?P<indent> *)(?P<name>[A-Za-z0-9_]+(?:/|\.py))(?:\s+(?P<description>\S.*))?$")


class TreeError(ValueError):
    """A line of the tree that cannot be read, named by its number."""


def tree_block(markdown: str, heading: str = HEADING) -> list[str]:
    """The lines of the first fenced code block after ``heading``."""
    lines = markdown.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == heading)
    except StopIteration:
        raise TreeError(f"no heading {heading!r}") from None
    fences = [i for i in range(start + 1, len(lines)) if lines[i].startswith("```")]
    if len(fences) < 2:
        raise TreeError(f"no fenced block after {heading!r}")
    return lines[fences[0] + 1: fences[1]]


def parse_tree(lines: list[str], roots=PACKAGES) -> dict[str, str]:
    """``{path: description}`` of a tree's lines: ``encoding/``, ``encoding/study.py``, ``encoding/io/`` ...

    Raises TreeError for a line that is not ``name  description``, a name without a description, an indentation
    that is not two spaces deeper than a package above it, a child of a module, a top-level name outside
    ``roots``, or a name listed twice.
    """
    entries: dict[str, str] = {}
    stack: list[str] = []  # the packages above the current line, outermost first
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        match = ENTRY.match(line)
        if not match:
            raise TreeError(f"line {number}: not 'name/ or name.py, then its description': {line.strip()!r}")
        indent, name, description = len(match["indent"]), match["name"], match["description"]
        if not description:
            raise TreeError(f"line {number}: {name} has no description")
        if indent % 2 or indent // 2 > len(stack):
            raise TreeError(f"line {number}: {name} is indented {indent} spaces, not under a package")
        level = indent // 2
        del stack[level:]
        if level == 0 and name.rstrip("/") not in roots:
            raise TreeError(f"line {number}: top-level {name} is not one of {', '.join(roots)}")
        if level == 0 and not name.endswith("/"):
            raise TreeError(f"line {number}: top-level {name} is a module, not a package")
        path = "".join(stack) + name
        if path in entries:
            raise TreeError(f"line {number}: {path} listed twice")
        entries[path] = description.strip()
        if name.endswith("/"):
            stack.append(name)
    return entries


def package_files(base: Path, roots=PACKAGES) -> set[str]:
    """Every module (``.py`` but ``__init__.py``) and every folder holding Python files under ``roots``."""
    found: set[str] = set()
    for root in roots:
        for module in (base / root).rglob("*.py"):
            relative = module.relative_to(base)
            if "__pycache__" in relative.parts:
                continue
            for depth in range(1, len(relative.parts)):
                found.add("/".join(relative.parts[:depth]) + "/")
            if module.name != "__init__.py":
                found.add(relative.as_posix())
    return found


def compare(listed, present) -> list[str]:
    """One line per difference: a file the tree misses, or a name the tree lists that is not there."""
    missing = sorted(set(present) - set(listed))
    extra = sorted(set(listed) - set(present))
    return ([f"not in docs/DESIGN.md's tree: {p}" for p in missing]
            + [f"in docs/DESIGN.md's tree but not in the repository: {p}" for p in extra])


# ---------------------------------------------------------------- the check itself, on made-up trees

MADE_UP = """\
# A design

## The package tree

```
encoding/            the library
  study.py             the study directory
  io/                  data in
    nifti.py             NIfTI maps
p2v/                 the application
  cli.py               the command
```
"""


def _made_up_package(base: Path) -> None:
    for path in ("encoding/__init__.py", "encoding/study.py", "encoding/io/__init__.py", "encoding/io/nifti.py",
                 "p2v/__init__.py", "p2v/cli.py"):
        (base / path).parent.mkdir(parents=True, exist_ok=True)
        (base / path).write_text('"""x"""\n')


def test_parser_reads_a_made_up_tree(tmp_path):
    entries = parse_tree(tree_block(MADE_UP))
    assert entries == {
        "encoding/": "the library",
        "encoding/study.py": "the study directory",
        "encoding/io/": "data in",
        "encoding/io/nifti.py": "NIfTI maps",
        "p2v/": "the application",
        "p2v/cli.py": "the command",
    }
    _made_up_package(tmp_path)
    assert compare(entries, package_files(tmp_path, roots=("encoding", "p2v"))) == []


def test_check_fails_on_a_module_the_tree_misses_and_one_it_invents(tmp_path):
    _made_up_package(tmp_path)
    (tmp_path / "encoding" / "io" / "gifti.py").write_text('"""x"""\n')
    (tmp_path / "encoding" / "viz").mkdir()
    (tmp_path / "encoding" / "viz" / "flatmaps.py").write_text('"""x"""\n')
    (tmp_path / "p2v" / "cli.py").unlink()
    (tmp_path / "encoding" / "__pycache__").mkdir()
    (tmp_path / "encoding" / "__pycache__" / "study.cpython-311.py").write_text("")
    problems = compare(parse_tree(tree_block(MADE_UP)), package_files(tmp_path, roots=("encoding", "p2v")))
    assert problems == [
        "not in docs/DESIGN.md's tree: encoding/io/gifti.py",
        "not in docs/DESIGN.md's tree: encoding/viz/",
        "not in docs/DESIGN.md's tree: encoding/viz/flatmaps.py",
        "in docs/DESIGN.md's tree but not in the repository: p2v/cli.py",
    ]


@pytest.mark.parametrize("tree, message", [
    ("encoding/  the library\n  study.py\n", "study.py has no description"),
    ("encoding/  the library\n    study.py  deep\n", "not under a package"),
    ("encoding/  the library\n  study.py  x\n    io.py  under a module\n", "not under a package"),
    ("encoding/  the library\n study.py  odd indent\n", "not under a package"),
    ("bench/  scripts\n", "top-level bench/ is not one of"),
    ("encoding/  the library\n  study.py  x\n  study.py  again\n", "encoding/study.py listed twice"),
    ("encoding/  the library\n  - study.py  a bullet\n", "not 'name/ or name.py"),
])
def test_parser_refuses_a_malformed_tree(tree, message):
    with pytest.raises(TreeError, match=re.escape(message)):
        parse_tree(tree.splitlines())


def test_a_missing_heading_or_block_is_an_error():
    with pytest.raises(TreeError, match="no heading"):
        tree_block("# nothing here\n")
    with pytest.raises(TreeError, match="no fenced block"):
        tree_block(f"{HEADING}\n\nno block\n")


# ---------------------------------------------------------------- the real tree


def test_design_tree_lists_every_module_and_subpackage():
    entries = parse_tree(tree_block(DESIGN.read_text()))
    assert set(PACKAGES) <= {p.rstrip("/") for p in entries if p.count("/") == 1 and p.endswith("/")}
    problems = compare(entries, package_files(ROOT))
    assert not problems, "docs/DESIGN.md's package tree has drifted:\n" + "\n".join(problems)
