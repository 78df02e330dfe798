"""The README and the contract pages against the code: the README's length and its Python example, the links
between the pages, every command and option in docs/cli.md, and every column, key and file that `p2v fit` and
`p2v report` write in docs/formats.md."""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FORMATS = ROOT / "docs" / "formats.md"
CLI = ROOT / "docs" / "cli.md"
DESIGN = ROOT / "docs" / "DESIGN.md"

#: Files the README links to that other work in progress adds (remove a name once its file is committed).
PENDING: set[str] = set()  # files a link may name before they are committed


def test_readme_fits_in_400_lines():
    assert len(README.read_text().splitlines()) <= 400


def test_readme_python_example_runs_on_arrays():
    """The README's first ```python block, run on small random arrays: r is one Pearson r per voxel."""
    block = re.search(r"```python\n(.*?)```", README.read_text(), re.S)
    assert block, "README has no ```python block"
    code = block.group(1)
    assert len(code.strip().splitlines()) == 3, "the README's example is three lines"
    rng = np.random.default_rng(0)
    X = rng.standard_normal((60, 12)).astype(np.float32)
    Y = (X @ rng.standard_normal((12, 4)) + rng.standard_normal((60, 4))).astype(np.float32)
    namespace = {"X_train": X[:45], "Y_train": Y[:45], "X_test": X[45:], "Y_test": Y[45:]}
    exec(compile(code, "README.md", "exec"), namespace)
    r = np.asarray(namespace["r"])
    assert r.shape == (4,) and np.all(np.isfinite(r)) and np.all(r > 0.5)


# ---------------------------------------------------------------- links

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but '-' and '_' dropped, spaces as '-'."""
    out = set()
    for line in markdown.splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


@pytest.mark.parametrize("page", [README, FORMATS, CLI, DESIGN], ids=lambda p: p.name)
def test_links_resolve(page):
    """Every relative link names a file (or folder) that exists, and a #anchor a heading of that page."""
    problems = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        relative = file.relative_to(ROOT).as_posix() if file.is_relative_to(ROOT) else str(file)
        if not file.exists():
            if relative not in PENDING:
                problems.append(f"{target}: no such file")
            continue
        if anchor and file.suffix == ".md" and anchor not in anchors(file.read_text()):
            problems.append(f"{target}: no heading #{anchor} in {relative}")
    assert not problems, f"{page.name}:\n" + "\n".join(problems)


def test_contracts_are_written_once():
    """The README and DESIGN link to the contracts; only formats.md and cli.md define one."""
    definition = re.compile(r"^(#+ .*|\*\*[^*]+)\(contract\)", re.M)
    for page in (README, DESIGN):
        assert not definition.findall(page.read_text()), f"{page.name} defines a contract: link to docs/ instead"
    for page in (FORMATS, CLI):
        assert definition.findall(page.read_text())


# ---------------------------------------------------------------- docs/cli.md against the parser


def sections(markdown: str) -> dict[str, str]:
    """``{"p2v fit": text of its section, ...}`` for headings ``## `p2v fit``` and ``### `p2v egomotion table```."""
    found = {}
    parts = re.split(r"^#{2,3} `(p2v[^`]*)`\s*$", markdown, flags=re.M)
    for name, text in zip(parts[1::2], parts[2::2]):
        found[name] = text
    return found


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def options(parser: argparse.ArgumentParser) -> list[str]:
    return [o for a in parser._actions if not isinstance(a, argparse._HelpAction) for o in a.option_strings
            if o.startswith("--")]


def test_cli_page_lists_every_command_and_option():
    from p2v.cli import build_parser
    from p2v.egomotion.cli import build_parser as egomotion_parser

    text = sections(CLI.read_text())
    commands = subcommands(build_parser())
    assert len(commands) == 12 and "twelve subcommands" in CLI.read_text()
    problems = []
    for name, parser in commands.items():
        section = text.get(f"p2v {name}")
        if section is None:
            problems.append(f"no section for p2v {name}")
            continue
        problems += [f"p2v {name}: {o} not described" for o in options(parser) if f"`{o}`" not in section]
    for name, parser in subcommands(egomotion_parser()).items():
        section = text.get(f"p2v egomotion {name}")
        if section is None:
            problems.append(f"no section for p2v egomotion {name}")
            continue
        shared = text.get("p2v egomotion", "")
        problems += [f"p2v egomotion {name}: {o} not described" for o in options(parser)
                     if f"`{o}`" not in section + shared]
    assert not problems, "docs/cli.md has drifted from the parser:\n" + "\n".join(problems)


# ---------------------------------------------------------------- docs/formats.md against what p2v writes


def documented(name: str, text: str) -> bool:
    """``name`` (a column, key or file stem) in backticks, a space's or ROI's name written as <space> / <roi>."""
    candidates = {name, re.sub(r"__.+$", "__<space>", name), re.sub(r"^[A-Z][A-Za-z0-9]*_", "<roi>_", name),
                  re.sub(r"^cv_r2?_mean$", "cv_<scoring>_mean", name)}
    return any(f"`{c}`" in text for c in candidates)


@pytest.fixture(scope="module")
def joint_job(tiny_job, tmp_path_factory):
    """A joint fit of the tests' study (it has a mask, so the maps are written) and its report."""
    from p2v.cli import main

    root = tmp_path_factory.mktemp("formats")
    fit = ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.gabor), "--features",
           str(tiny_job.categories), "--joint", "--joint-iter", "3", "--out", str(root / "FIT")]
    assert main(fit) == 0
    assert main(["report", "--fit", str(root / "FIT"), "--n-bootstrap", "20", "--out", str(root / "R")]) == 0
    return root


def test_formats_page_names_every_fit_column_key_and_map(joint_job):
    text = FORMATS.read_text()
    fit = joint_job / "FIT"
    columns = (fit / "voxels.tsv").read_text().splitlines()[0].split("\t")
    meta = json.loads((fit / "fit.json").read_text())
    problems = [f"voxels.tsv column {c}" for c in columns if not documented(c, text)]
    problems += [f"fit.json key {k}" for k in meta if not documented(k, text)]
    problems += [f"fit.json joint key {k}" for k in meta["joint"] if not documented(k, text)]
    maps = [p.name.split(".")[0] for p in fit.glob("*.nii.gz")]
    assert "joint_slope" in maps and "best_space" in maps
    problems += [f"map {m}.nii.gz" for m in maps if not documented(m, text)]
    assert not problems, "docs/formats.md misses what p2v fit writes:\n" + "\n".join(problems)
    section = text[text.index("### voxels.tsv"): text.index("### fit.json")]
    order = [re.sub(r"__.+$", "__<space>", c) for c in columns]
    positions = [section.index(f"`{c}`") for c in dict.fromkeys(order)]
    assert positions == sorted(positions), "voxels.tsv's columns are described in the order they are written"


def test_formats_page_names_every_report_file_and_key(joint_job):
    text = FORMATS.read_text()
    report = joint_job / "R"
    problems = [f"file {p.name}" for p in report.iterdir() if f"`{p.name}`" not in text]
    header = (report / "table.csv").read_text().splitlines()[0].split(",")
    problems += [f"table.csv column {c}" for c in header if not documented(c, text)]
    summary = json.loads((report / "report.json").read_text())
    problems += [f"report.json key {k}" for k in summary if not documented(k, text)]
    assert not problems, "docs/formats.md misses what p2v report writes:\n" + "\n".join(problems)
