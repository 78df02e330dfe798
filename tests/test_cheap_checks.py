"""Validate, then compute: each command refuses bad input in one line before its expensive first step.

`p2v import` before reading a beta; `fit` before reading a response; `extract` before building a network;
`tuning` before refitting a voxel; `sweep` before running a unit.
"""
from __future__ import annotations

import numpy as np
import pytest

import encoding.io.volume
from p2v.cli import main
from test_nifti import write_order, inputs  # noqa: F401  (the fixture: small betas, orders, stimuli and masks)


def _argv(paths, out):
    return ["import", "--betas-train", *map(str, paths["betas_train"]), "--betas-test", *map(str, paths["betas_test"]),
            "--order-train", str(paths["order_train"]), "--order-test", str(paths["order_test"]),
            "--stimuli-train", str(paths["stimuli_train"]), "--stimuli-test", str(paths["stimuli_test"]),
            "--roi", *paths["roi_masks"], "--out", str(out)]


@pytest.mark.parametrize("bad", ["image index past the stimuli", "fewer rows than volumes", "existing output"])
def test_bad_hand_over_is_refused_before_any_beta_is_read(inputs, tmp_path, monkeypatch, capsys, bad):  # noqa: F811
    paths, truth = inputs
    out = tmp_path / "S"
    if bad == "image index past the stimuli":
        order = truth["order_test"].copy()
        order[-1] = 99  # the test split has 3 images
        write_order(paths["order_test"], order)
        names = "order_test.tsv"
    elif bad == "fewer rows than volumes":
        write_order(paths["order_train"], truth["order_train"][:-1])
        names = "order_train.tsv"
    else:
        out.mkdir()
        names = "already exists"

    def no_betas(*args, **kwargs):
        raise AssertionError("a beta was read before the inputs were checked")

    monkeypatch.setattr(encoding.io.volume, "gather_responses", no_betas)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(_argv(paths, out)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and names in err and "AssertionError" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, not even a temporary
    assert bad == "existing output" or not out.exists()


def test_good_hand_over_still_reads_the_betas(inputs, tmp_path):  # noqa: F811
    paths, truth = inputs
    assert main(_argv(paths, tmp_path / "S")) == 0
    responses = np.load(tmp_path / "S" / "responses_test.npy")
    assert responses.shape == (3, 3, int(truth["v1"].sum() + truth["ffa"].sum()))


def _refused_before(capsys, argv, expect: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and expect in err and "AssertionError" not in err


def _forbid(monkeypatch, module, name: str) -> None:
    def expensive(*args, **kwargs):
        raise AssertionError(f"{name} ran before the inputs were checked")

    monkeypatch.setattr(module, name, expensive)


@pytest.mark.parametrize("extra, expect", [
    (["--cv", "1"], "--cv must be between 2"),
    (["--spaces", "conv9"], "unknown space(s) conv9"),
    (["--alphas", "-1"], "--alphas must be positive"),
    (["--voxel-batch", "0"], "--voxel-batch must be at least 1"),
])
def test_fit_refuses_before_reading_a_response(tiny_job, tmp_path, monkeypatch, capsys, extra, expect):
    import p2v.fit.pipeline

    _forbid(monkeypatch, p2v.fit.pipeline, "usable_voxels")  # the first read of the responses
    _refused_before(capsys, ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.gabor), *extra,
                             "--out", str(tmp_path / "F")], expect)
    assert not (tmp_path / "F").exists()


@pytest.mark.parametrize("case, expect", [("a file in the way", "is not a feature store"),
                                          ("bad batch", "--batch-size must be at least 1")])
def test_extract_refuses_before_building_a_network(tiny_job, tmp_path, monkeypatch, capsys, case, expect):
    import features.extract

    _forbid(monkeypatch, features.extract, "make_source")
    out = tmp_path / "X"
    if case == "a file in the way":
        out.write_text("not a store")
    argv = ["extract", "--study", str(tiny_job.study), "--model", "alexnet", "--out", str(out)]
    _refused_before(capsys, argv + (["--batch-size", "0"] if case == "bad batch" else []), expect)


@pytest.mark.parametrize("extra, expect", [(["--k", "0"], "--k, --batch-size"), (["--voxels", "999999"], "not fitted")])
def test_tuning_refuses_before_refitting_a_voxel(tiny_job, tmp_path, monkeypatch, capsys, extra, expect):
    import p2v.tuning

    _forbid(monkeypatch, p2v.tuning, "fit_voxel_models")
    _refused_before(capsys, ["tuning", "--fit", str(tiny_job.fit_convnet), *extra, "--out", str(tmp_path / "T")], expect)
    assert not (tmp_path / "T").exists()


def test_sweep_refuses_a_missing_study_before_running_a_unit(tiny_job, tmp_path, monkeypatch, capsys):
    import p2v.sweep

    _forbid(monkeypatch, p2v.sweep, "run_extraction")
    plan = tmp_path / "plan.toml"
    plan.write_text(f'out = "out"\n[[subjects]]\nname = "A"\nstudy = "{tiny_job.study}"\n'
                    f'[[subjects]]\nname = "B"\nstudy = "no_such_study"\n[[models]]\nmodel = "gabor"\n')
    _refused_before(capsys, ["sweep", "--plan", str(plan)], "subject B")
    assert not (tmp_path / "out").exists()
