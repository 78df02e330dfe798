"""p2v page: one self-contained HTML page per analysis, read back as a parser and an image decoder see it."""
from __future__ import annotations

import base64
import csv
import html
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from p2v.cli import main

SECTIONS = ["study", "fit", "table", "maps", "layers", "partition", "tuning", "voxels"]


@pytest.fixture(scope="module")
def analysis(tiny_job, tmp_path_factory):
    """The demo's steps after the fits, on the tiny study: report, figures, tuning, page."""
    root = tmp_path_factory.mktemp("page")
    out = {name: root / name for name in ("report", "figures", "tuning", "page")}
    steps = [
        ["report", "--fit", str(tiny_job.fit_convnet), "--fit", str(tiny_job.fit_baseline), "--labels",
         "ConvNet,Baseline", "--n-bootstrap", "100", "--out", str(out["report"])],
        ["figures", "--fit", str(tiny_job.fit_convnet), "--out", str(out["figures"])],
        ["tuning", "--fit", str(tiny_job.fit_convnet), "--n-images", "64", "--k", "2", "--out", str(out["tuning"])],
        ["page", "--fit", str(tiny_job.fit_convnet), "--fit", str(tiny_job.fit_baseline), "--labels",
         "ConvNet,Baseline", "--report", str(out["report"]), "--figures", str(out["figures"]), "--tuning",
         str(out["tuning"]), "--out", str(out["page"])],
    ]
    for argv in steps:
        assert main(argv) == 0, argv
    out["html"] = (out["page"] / "index.html").read_text(encoding="utf-8")
    out["job"] = tiny_job
    return out


class Elements(HTMLParser):
    """Every start tag with its attributes, and the text of each JSON data block by id."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.data: dict[str, str] = {}
        self._in = None
        self.cells: list[list[str]] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append((tag, attrs))
        if tag == "script" and attrs.get("type") == "application/json":
            self._in = attrs["id"]
            self.data[self._in] = ""

    def handle_endtag(self, tag):
        if tag == "script":
            self._in = None

    def handle_data(self, data):
        if self._in:
            self.data[self._in] += data


def parse(text: str) -> Elements:
    parser = Elements()
    parser.feed(text)
    return parser


def decode_png(uri: str) -> np.ndarray:
    assert uri.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1]))).convert("RGB"))


def read_voxels(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle, delimiter="\t"))


def test_nothing_refers_to_the_network(analysis):
    page = analysis["html"]
    for text in (page, html.unescape(page)):  # the viewer's srcdoc is escaped once
        assert not re.search(r"""(?:src|href|action)\s*=\s*["']?\s*(?:https?:|//|ftp:)""", text, re.I)
        assert not re.search(r"""url\(\s*["']?\s*(?:https?:|//)""", text, re.I)
        assert not re.search(r"<link\b", text, re.I) and not re.search(r"@import", text, re.I)
    for tag, attrs in parse(page).tags:
        for name in ("src", "href"):
            value = attrs.get(name)
            if value is not None:
                assert value.startswith(("data:", "#")), (tag, name, value[:80])


def test_every_image_is_an_embedded_png_that_decodes(analysis):
    images = [attrs for tag, attrs in parse(analysis["html"]).tags if tag == "img"]
    # bars, 2 fits x (accuracy, layer, histogram), figures has no brain/partition here, one montage
    assert len(images) == 1 + 2 * 3 + 1
    for attrs in images:
        pixels = decode_png(attrs["src"])
        assert pixels.shape[0] > 50 and pixels.shape[1] > 50
        assert pixels.std() > 10, attrs.get("alt")  # a drawing, not a blank canvas
        assert pixels.shape[1] <= 900


def test_sections_come_in_the_protocols_order(analysis):
    ids = [attrs["id"] for tag, attrs in parse(analysis["html"]).tags if tag == "section"]
    assert ids == SECTIONS


def test_hover_positions_are_the_voxels_pixels(analysis):
    """At each fitted voxel's recorded pixel the accuracy map shows that voxel's colour (viridis of its r), but
    where an ROI's name is written over the voxel (two voxels either side of the label's centre)."""
    from encoding.viz.flatmaps import roi_label_positions, voxel_pitch
    from encoding.viz.colours import accuracy_colors, accuracy_vmax

    parsed = parse(analysis["html"])
    src = {attrs.get("data-voxels"): attrs["src"] for tag, attrs in parsed.tags if tag == "img"}
    rows = read_voxels(analysis["job"].fit_convnet / "voxels.tsv")
    stationary = np.array([r["stationary"] == "true" for r in rows])
    test_r = np.array([float(r["test_r"]) if r["stationary"] == "true" else np.nan for r in rows])
    expected = accuracy_colors(test_r, stationary, accuracy_vmax(test_r))[:, :3] * 255
    voxels = json.loads(parsed.data["flatmap-0-accuracy"])
    pixels = decode_png(src["flatmap-0-accuracy"])
    assert pixels.shape[:2] == (voxels["height"], voxels["width"]) and voxels["half"] > 2
    assert voxels["roi"] == [r["roi"] for r in rows] and voxels["voxel"] == list(range(len(rows)))
    at = pixels[np.round(voxels["py"]).astype(int), np.round(voxels["px"]).astype(int)].astype(float)
    x, y = (np.array([float(r[c]) for r in read_voxels(analysis["job"].study / "voxels.tsv")]) for c in "xy")
    roi = np.array([r["roi"] for r in rows], dtype=object)
    pitch = voxel_pitch(x, y)
    labelled = np.zeros(len(x), bool)
    for lx, ly in roi_label_positions(x, y, roi, sorted(set(roi))).values():
        labelled |= (np.abs(x - lx) < 2.5 * pitch) & (np.abs(y - ly) < 0.5 * pitch)
    fitted = np.flatnonzero(stationary & ~labelled)
    assert len(fitted) > 0.75 * stationary.sum()
    assert np.abs(at[fitted] - expected[fitted]).max() <= 3
    # half a square further out is no longer the voxel's colour everywhere: the positions are centres, not corners
    off = pixels[np.round(voxels["py"]).astype(int), np.round(np.array(voxels["px"]) + 2.2 * voxels["half"]).astype(int)]
    assert np.abs(off[fitted].astype(float) - expected[fitted]).max() > 20
    named = {k: v for k, v in zip(voxels["voxel"], voxels["test_r"]) if v is not None}
    np.testing.assert_allclose([named[v] for v in fitted], test_r[fitted], atol=1e-4)


def _table_rows(page: str, table_id: str) -> list[list[str]]:
    body = re.search(rf'<table[^>]*id="{table_id}".*?<tbody>(.*?)</tbody>', page, re.S).group(1)
    return [[html.unescape(re.sub("<[^>]+>", "", c)) for c in re.findall(r"<td[^>]*>(.*?)</td>", row)]
            for row in re.findall(r"<tr>(.*?)</tr>", body)]


def test_best_voxels_are_the_top_of_each_roi(analysis):
    rows = _table_rows(analysis["html"], "best-voxels")
    for label, fit in (("ConvNet", analysis["job"].fit_convnet), ("Baseline", analysis["job"].fit_baseline)):
        table = read_voxels(fit / "voxels.tsv")
        for roi in sorted({r["roi"] for r in table}):
            fitted = {int(r["voxel"]): float(r["test_r"]) for r in table if r["roi"] == roi and r["stationary"] == "true"}
            listed = [int(r[2]) for r in rows if r[0] == label and r[1] == roi]
            assert len(listed) == min(10, len(fitted)) and len(set(listed)) == len(listed)
            rest = [r for v, r in fitted.items() if v not in listed]
            assert min(fitted[v] for v in listed) >= max(rest, default=-1.0)
            for r in (r for r in rows if r[0] == label and r[1] == roi):
                source = next(t for t in table if int(t["voxel"]) == int(r[2]))
                assert abs(float(r[3]) - float(source["test_r"])) < 5e-4 and r[5] == source["best_space"]


def test_study_section_counts_kept_and_dropped(analysis):
    rows = {r[0]: r[1:] for r in _table_rows(analysis["html"], "roi-filter")}
    tables = [read_voxels(analysis["job"].fit_convnet / "voxels.tsv"),
              read_voxels(analysis["job"].fit_baseline / "voxels.tsv")]
    assert set(rows) == {r["roi"] for r in tables[0]}
    for roi, cells in rows.items():
        n = sum(r["roi"] == roi for r in tables[0])
        kept = [sum(r["roi"] == roi and r["stationary"] == "true" for r in t) for t in tables]
        assert cells == [str(v) for v in (n, *kept, *(n - k for k in kept))], roi
    design = json.loads((analysis["job"].study / "study.json").read_text())["design"]
    assert _table_rows(analysis["html"], "design") == [
        ["train", str(design["n_train"]), str(design["repeats_train"]), str(design["n_train"] * design["repeats_train"])],
        ["test", str(design["n_test"]), str(design["repeats_test"]), str(design["n_test"] * design["repeats_test"])]]
    # the filter's source as fit.json records it: the default is the seed's training presentations
    assert json.loads((analysis["job"].fit_convnet / "fit.json").read_text())["p_snr_from"] == "train"
    assert "computed from the training presentations" in analysis["html"].split('<section id="fit"')[0]


def test_seed_table_only_for_the_seeds_presets(analysis):
    from encoding.page.analysis_page import read_inputs
    from encoding.page.sections import table_section
    from encoding.report.published import SEED_TABLE_9_1

    job = analysis["job"]
    inputs = read_inputs([job.fit_convnet, job.fit_baseline], ["ConvNet", "Baseline"], report=analysis["report"])
    assert "Beside the seed" not in table_section(inputs)  # the tiny preset's design is not the seed's
    for study in inputs.studies:
        study.metadata["preset"] = "small"
    shown = table_section(inputs)
    assert "Beside the seed" in shown
    for row in SEED_TABLE_9_1:
        assert all(f"({m:.1f})</td>" in shown for m in row.mean)


def _section_tables(page: str, section: str) -> list[dict]:
    """The tables of one ``<section id=...>`` of the page, parsed: header cells and body rows of text cells."""
    body = re.search(rf'<section id="{section}".*?</section>', page, re.S).group(0)
    tables = []
    for table in re.findall(r"<table[^>]*>(.*?)</table>", body, re.S):
        head = [html.unescape(re.sub("<[^>]+>", "", c)).strip() for c in re.findall(r"<th[^>]*>(.*?)</th>", table)]
        rows = [[html.unescape(re.sub("<[^>]+>", "", c)).strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", row)]
                for row in re.findall(r"<tr>(.*?)</tr>", table.split("</thead>")[-1], re.S)]
        tables.append({"head": head, "rows": rows})
    return tables


def test_without_a_report_the_table_is_computed(analysis, tmp_path, capsys):
    """The page computes the ROI table itself: its row of voxel counts, read from the table section's parsed
    cells, is each ROI's stationary / all count of voxels.tsv, cell by cell under that ROI's column."""
    job = analysis["job"]
    assert main(["page", "--fit", str(job.fit_convnet), "--out", str(tmp_path / "P")]) == 0
    page = (tmp_path / "P" / "index.html").read_text()
    table = _section_tables(page, "table")[0]
    rows = [r for r in table["rows"] if r[:2] == ["voxels (stationary / all)", job.fit_convnet.name]]  # no --labels
    assert len(rows) == 1
    voxels = read_voxels(job.fit_convnet / "voxels.tsv")
    rois = table["head"][2:]
    assert sorted(rois) == sorted({r["roi"] for r in voxels})
    for roi, cell in zip(rois, rows[0][2:]):
        inside = [r for r in voxels if r["roi"] == roi]
        assert cell == f"{sum(r['stationary'] == 'true' for r in inside)} / {len(inside)}", roi
    assert main(["page", "--fit", str(job.fit_convnet), "--out", str(tmp_path / "P")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["page", "--fit", str(job.fit_convnet), "--figures", str(job.study), "--out", str(tmp_path / "Q")]) == 2
    assert "has no figures.json" in capsys.readouterr().err and not (tmp_path / "Q").exists()


def test_demo_ends_by_printing_the_path_of_its_page(analysis, tmp_path, monkeypatch, capsys):
    """``p2v demo``'s last line names the page it wrote: an absolute path to an existing index.html whose
    sections are the page's. The steps before the page are replaced by copies of the tiny job's outputs (their
    own tests run them); the page step is the real one."""
    import shutil

    from p2v.demo import run_demo

    job = analysis["job"]
    made = {"study": job.study, "fit_convnet": job.fit_convnet, "fit_baseline": job.fit_baseline,
            "report": analysis["report"], "figures": analysis["figures"], "tuning": analysis["tuning"]}

    def copy_of(name_of):
        def step(*args, out, **kwargs):
            source = made.get(name_of(Path(out)))
            if source is not None:
                shutil.copytree(source, out)
            else:
                Path(out).mkdir()  # a feature store the copied fits no longer read
        return step

    by_name = copy_of(lambda out: out.name)
    for target in ("p2v.simulate.simulate_preset", "features.extract.extract_study", "p2v.fit.pipeline.fit_study",
                   "encoding.report.write.write_report", "encoding.viz.fit_figures.write_figures", "p2v.tuning.run_tuning"):
        monkeypatch.setattr(target, by_name)
    paths = run_demo(out=tmp_path / "demo", preset="tiny")
    last = capsys.readouterr().out.strip().splitlines()[-1]
    prefix = "The analysis on one page (open it in a browser): "
    assert last.startswith(prefix)
    printed = Path(last[len(prefix):])
    assert printed.is_absolute() and printed == (paths["page"] / "index.html").resolve() and printed.is_file()
    ids = [attrs["id"] for tag, attrs in parse(printed.read_text(encoding="utf-8")).tags if tag == "section"]
    assert ids == SECTIONS


def test_in_a_real_browser(analysis, tmp_path):
    """Headless Chromium opens the page from file://: no console error, no request beyond file:/data:, every
    image decoded, the hover names the voxel under the mouse, and the screenshot is a picture."""
    from headless import chromium_or_skip, visit  # tests/headless.py

    executable = chromium_or_skip()
    rows = read_voxels(analysis["job"].fit_convnet / "voxels.tsv")
    fitted = [r for r in rows if r["stationary"] == "true"]
    best = max(fitted, key=lambda r: float(r["test_r"]))  # a voxel the page must know by its own data
    result = visit(analysis["page"] / "index.html", executable, voxel=int(best["voxel"]))
    assert result.errors == [] and result.requests == []
    assert len(result.images) == 8 and all(i["decoded"] and i["naturalWidth"] > 0 for i in result.images)
    expected = f"{best['roi']} · voxel {best['voxel']} · test r {float(best['test_r']):.3f} · best layer {best['best_space']}"
    assert result.hover["readout"] == expected and result.hover["tooltip"] == expected
    shot = np.asarray(Image.open(io.BytesIO(result.screenshot)).convert("RGB"))
    assert shot.shape[:2] == (900, 1280)
    assert shot.std() > 20 and len(np.unique(shot.reshape(-1, 3), axis=0)) > 200


def test_a_missing_browser_skips_for_a_user_and_fails_where_ci_requires_it(monkeypatch, tmp_path):
    """tests/headless.py's chromium_or_skip with no chromium on PATH: a skip that says why, or, with
    P2V_REQUIRE_BROWSER set (as .ci/run sets it), a failure. The outcomes are caught and compared, so that a
    helper which skips where it should fail makes this test fail instead of skipping it."""
    from headless import REQUIRE_BROWSER, chromium_or_skip

    def outcome() -> tuple[str, str]:
        try:
            found = chromium_or_skip()
        except pytest.skip.Exception as exc:
            return "skip", str(exc)
        except pytest.fail.Exception as exc:
            return "fail", str(exc)
        return "found", found

    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no browser of any name
    for unset in ("", "0"):
        monkeypatch.setenv(REQUIRE_BROWSER, unset)
        kind, said = outcome()
        assert kind == "skip" and "chromium not found" in said
    monkeypatch.setenv(REQUIRE_BROWSER, "1")
    kind, said = outcome()
    assert kind == "fail" and "P2V_REQUIRE_BROWSER is set" in said
    (tmp_path / "chromium").write_text("#!/bin/sh\n")
    (tmp_path / "chromium").chmod(0o755)
    assert outcome() == ("found", str(tmp_path / "chromium"))


def test_ci_fails_when_chromium_cannot_be_installed(tmp_path):
    """.ci/run on a PATH without chromium whose apt-get fails: it exits non-zero and never reaches ``make test``
    (the tools it needs besides are linked in; apt-get and make are stand-ins that record their calls)."""
    import shutil
    import subprocess

    root = Path(__file__).resolve().parents[1]
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for tool in ("dirname", "env", "bash"):
        (bin_ / tool).symlink_to(shutil.which(tool))
    calls = tmp_path / "calls"
    for tool, code in (("apt-get", 100), ("make", 0)):
        (bin_ / tool).write_text(f'#!{shutil.which("bash")}\necho "{tool} $*" >> {calls}\nexit {code}\n')
        (bin_ / tool).chmod(0o755)
    done = subprocess.run([shutil.which("bash"), str(root / ".ci" / "run")], env={"PATH": str(bin_), "CI": "true"},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0, done.stdout + done.stderr
    assert "chromium could not be installed" in done.stderr
    recorded = calls.read_text().splitlines()
    assert recorded and all(line.startswith("apt-get") for line in recorded)  # make test never ran
