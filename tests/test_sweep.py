"""``p2v sweep``: a plan of subjects x models, a worker killed mid-sweep, resuming, the summary table."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import distributed  # the test extra has it: missing, this module fails rather than skips
import numpy as np
import pytest

from p2v.cli import main
from encoding.base.errors import InputError
from p2v.fit.pipeline import fit_study
from encoding.study import load_study, save_study
from p2v.plan import load_plan, plan_units, unit_fingerprint
from p2v.sweep import run_sweep
from encoding.base.tsv import read_tsv

PLAN = """
out = "sweep"

[[subjects]]
name = "A"
study = "{study_a}"

[[subjects]]
name = "B"
study = "S_B"

[[models]]
name = "gabor"
model = "gabor"

[[models]]
model = "categories"

[[models]]
name = "alexnet"
model = "alexnet"
store = "{alexnet}"     # extracted already: used, not extracted again

[[fits]]
name = "baseline"
models = ["gabor", "categories"]

[[fits]]
name = "convnet"
models = ["alexnet"]
spaces = ["fc6", "fc7"]

[report]
n_bootstrap = 50
"""


class KillOnce(distributed.WorkerPlugin):
    """Kill the worker process (no clean-up, like a lost node) when it starts its first CV unit.

    The flag file makes it happen once, on one worker, even though the nanny
    restarts the worker and the plugin with it.
    """

    def __init__(self, flag: str, prefix: str = "p2v-cv-"):
        self.flag, self.prefix = flag, prefix

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and str(key).startswith(self.prefix):
            try:
                os.close(os.open(self.flag, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                return
            os._exit(1)


@contextlib.contextmanager
def one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def write_plan(root: Path, tiny_job, text: str = PLAN) -> Path:
    plan = root / "plan.toml"
    plan.write_text(text.format(study_a=tiny_job.study, alexnet=tiny_job.alexnet))
    return plan


@pytest.fixture(scope="module")
def swept(tiny_job, tmp_path_factory):
    """The sweep run on 2 worker processes, one of them killed while it works on a fit."""
    root = tmp_path_factory.mktemp("sweep")
    study = load_study(tiny_job.study, mmap=False)  # subject B: the same images, other noise
    rng = np.random.default_rng(7)
    for split in ("train", "test"):
        R = getattr(study, f"responses_{split}")
        setattr(study, f"responses_{split}", (R + 0.5 * rng.standard_normal(R.shape)).astype(np.float32))
    study.subject = "B"
    save_study(study, root / "S_B")
    plan = write_plan(root, tiny_job)
    flag = root / "killed.flag"
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    outcomes = []
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        client.register_plugin(KillOnce(str(flag)))
        start = time.perf_counter()
        result = run_sweep(plan, client=client, progress=False, on_unit=outcomes.append)
        seconds = time.perf_counter() - start
    return root, load_plan(plan), result, flag, outcomes, seconds


def test_sweep_survives_a_killed_worker_with_the_same_results(swept):
    root, plan, result, flag, outcomes, _ = swept
    assert flag.exists()  # a worker did die, in the middle of a fit
    assert result.failed == [] and result.count("done") == 8 == len(outcomes)
    for subject in plan.subjects:
        for fit in plan.fits:
            out = plan.fit_path(subject, fit)
            stores = [plan.store_path(subject, plan.model(m)) for m in fit.models]
            reference = root / "reference" / subject.name / fit.name
            batch = json.loads((out / "fit.json").read_text())["voxel_batch"]  # the batches the sweep's fit used
            with one_torch_thread():  # the same batches in one process: the same sums in the same order
                fit_study(subject.study, stores, reference, spaces=fit.spaces, verbose=False, voxel_batch=batch)
            a, b = read_tsv(reference / "voxels.tsv"), read_tsv(out / "voxels.tsv")
            assert list(a) == list(b)
            for column in a:
                np.testing.assert_array_equal(b[column], a[column], err_msg=f"{out} {column}")
            assert json.loads((out / "fit.json").read_text())["engine"] == "dask"


def test_summary_counts_come_from_the_fits(swept):
    root, plan, result, *_ = swept
    table = result.table
    assert table.labels == ["A/baseline", "A/convnet", "B/baseline", "B/convnet"]
    for f, label in enumerate(table.labels):
        subject, fit = label.split("/")
        t = read_tsv(plan.out / "fits" / subject / fit / "voxels.tsv")
        stationary = np.array([str(v).lower() == "true" for v in t["stationary"]])
        significant = np.array([str(v).lower() == "true" for v in t["significant"]])
        for r, roi in enumerate(table.rois):
            in_roi = (t["roi"] == roi) & stationary
            assert table.n_voxels[f, r] == in_roi.sum()
            assert table.n_significant[f, r] == (in_roi & significant).sum()
    summary = (plan.out / "summary.md").read_text()
    assert "8 done, 0 skipped, 0 failed" in summary and "B/convnet" in summary
    assert [line.split(",")[0] for line in (plan.out / "summary.csv").read_text().splitlines()[1:]] == table.labels
    for subject in ("A", "B"):  # the ROI report of each subject, one row per fit
        rows = (plan.out / "reports" / subject / "table.csv").read_text().splitlines()[1:]
        assert [r.split(",")[0] for r in rows] == ["baseline", "convnet"]
        page = (plan.out / "pages" / subject / "index.html").read_text()  # and its page, both fits on it
        assert 'id="flatmap-1-accuracy"' in page and "<td>convnet</td>" in page
    index = (plan.out / "index.html").read_text()
    assert 'href="pages/A/index.html"' in index and 'href="pages/B/index.html"' in index and "B/convnet" in index
    units = read_tsv(plan.out / "units.tsv")
    assert list(units["status"]) == ["done"] * 8


def test_rerun_skips_finished_units_and_redoes_lost_ones(swept, capsys):
    root, plan, *_ = swept
    fits = [plan.fit_path(s, f) for s in plan.subjects for f in plan.fits]
    stamps = {p: (p / "fit.json").stat().st_mtime_ns for p in fits}
    again = run_sweep(plan, progress=False)  # in this process: nothing left to do
    assert again.count("skipped") == 8 and again.count("done") == 0
    assert {p: (p / "fit.json").stat().st_mtime_ns for p in fits} == stamps

    # A crash mid-fit leaves no fit directory, maybe a temporary; a lost marker is a unit not done.
    lost = plan.out / "fits" / "B" / "baseline"
    before = read_tsv(lost / "voxels.tsv")
    batch_before = json.loads((lost / "fit.json").read_text())["voxel_batch"]
    shutil.rmtree(lost)
    (lost.parent / ".baseline.tmp-crashed").mkdir()
    (plan.out / "state" / "fit--A--convnet.json").unlink()
    with one_torch_thread():
        redo = run_sweep(plan, progress=False)
    status = {(o.subject, o.name): o.status for o in redo.outcomes if o.kind == "fit"}
    assert status == {("A", "baseline"): "skipped", ("A", "convnet"): "done",
                      ("B", "baseline"): "done", ("B", "convnet"): "skipped"}
    assert redo.count("skipped") == 6
    assert sorted(p.name for p in lost.parent.iterdir()) == ["baseline", "convnet"]
    after = read_tsv(lost / "voxels.tsv")
    np.testing.assert_array_equal(after["alpha"], before["alpha"])
    if json.loads((lost / "fit.json").read_text())["voxel_batch"] == batch_before:  # the same batches: the same bits
        np.testing.assert_array_equal(after["test_r"], before["test_r"])
    else:  # the cluster had another size: other batches, a different rounding of the same fit (not a derived bound)
        np.testing.assert_allclose(after["test_r"], before["test_r"], rtol=0, atol=1e-6, equal_nan=True)
    assert "0 done, 8 skipped" in (capsys.readouterr(), main(["sweep", "--plan", str(plan.path)]),
                                   capsys.readouterr().out)[2]


def test_fingerprints_follow_what_makes_a_unit(swept, tiny_job):
    root, plan, *_ = swept
    units = {u.label: u for u in plan_units(plan)}
    fit, extraction = units["fit B/baseline"], units["extract B/gabor"]
    assert unit_fingerprint(plan, fit) == unit_fingerprint(load_plan(plan.path), fit)  # stable across reloads
    other = root / "plan_p01.toml"  # beside the first plan: the same out, stores and fits; another threshold
    other.write_text(PLAN.replace("n_bootstrap = 50", "n_bootstrap = 50\n\n[fit]\np = 0.01").format(
        study_a=tiny_job.study, alexnet=tiny_job.alexnet))
    changed = load_plan(other)
    b_fit = next(u for u in plan_units(changed) if u.label == "fit B/baseline")
    assert b_fit.path == fit.path and changed.fit.p == 0.01
    assert unit_fingerprint(changed, b_fit) != unit_fingerprint(plan, fit)
    b_gabor = next(u for u in plan_units(changed) if u.label == "extract B/gabor")
    assert unit_fingerprint(changed, b_gabor) == unit_fingerprint(plan, extraction)  # features do not depend on p
    responses = plan.subjects[1].study / "responses_test.npy"
    before = (unit_fingerprint(plan, fit), unit_fingerprint(plan, extraction))
    stat = responses.stat()
    os.utime(responses, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    try:  # a study changed in place makes its units stale
        after = (unit_fingerprint(plan, fit), unit_fingerprint(plan, extraction))
        assert after[0] != before[0] and after[1] != before[1]
    finally:
        os.utime(responses, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert unit_fingerprint(plan, fit) == before[0]


def test_a_failed_extraction_fails_its_fits_only(tiny_job, tmp_path):
    """A study without categories.tsv cannot give the categories space; the sweep says so and exits 1."""
    shutil.copytree(tiny_job.study, tmp_path / "S_nocat")
    (tmp_path / "S_nocat" / "categories.tsv").unlink()
    plan = tmp_path / "plan.toml"
    plan.write_text(f'out = "out"\n[[subjects]]\nname = "C"\nstudy = "S_nocat"\n'
                    f'[[models]]\nmodel = "categories"\n[[models]]\nname = "alexnet"\nmodel = "alexnet"\n'
                    f'store = "{tiny_job.alexnet}"\n'
                    f'[[fits]]\nmodels = ["categories"]\n[[fits]]\nmodels = ["alexnet"]\nspaces = ["fc7"]\n'
                    f'[report]\nn_bootstrap = 10\n')
    result = run_sweep(plan, progress=False)
    status = {(o.kind, o.name): (o.status, o.error) for o in result.outcomes}
    assert status[("extract", "categories")][0] == "failed" and "categories.tsv" in status[("extract", "categories")][1]
    assert status[("fit", "categories")][0] == "failed" and "could not be made" in status[("fit", "categories")][1]
    assert status[("fit", "alexnet")][0] == "done"
    assert result.table.labels == ["C/alexnet"]
    assert main(["sweep", "--plan", str(plan)]) == 1  # the failed units are tried again, and fail again


@pytest.mark.parametrize("text, message", [
    ('out = "o"\n[[subjects]]\nstudy = "S"\n', "at least one"),
    ('out = "o"\nnoise = 1\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n', "unknown top-level key"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\nlayer = ["x"]\n', "unknown key"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[[fits]]\nmodels = ["vgg"]\n', "vgg"),
    ('out = "o"\n[[subjects]]\nname = "a b"\nstudy = "S"\n[[models]]\nmodel = "gabor"\n', "name"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[[models]]\nmodel = "gabor"\n', "distinct"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[fit]\ncv = 1\n', "cv"),
    ('[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n', "missing 'out'"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[fit]\ncv = "5"\n', "cv must be int"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[fit]\np_snr_from = "both"\n', "p_snr_from must be one of"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\nfast = 1\n', "fast must be bool"),
    ('out = "o"\n[[subjects]]\nstudy = "S"\n[[models]]\nmodel = "gabor"\n[[fits]]\nmodels = "gabor"\n', "list of names"),
    ('out = "o"\n[[subjects]\n', "not valid TOML"),
])
def test_bad_plans_are_refused_naming_the_file(tmp_path, text, message):
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        load_plan(plan)
    assert str(plan) in str(info.value)
    assert main(["sweep", "--plan", str(plan)]) == 2
