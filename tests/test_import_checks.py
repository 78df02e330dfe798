"""`p2v import` checks what headers and tables can tell before it reads a single beta."""
from __future__ import annotations

import numpy as np
import pytest

import encoding.nifti
from encoding.cli import main
from test_nifti import _order, inputs  # noqa: F401  (the fixture: small betas, orders, stimuli and masks)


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
        _order(paths["order_test"], order)
        names = "order_test.tsv"
    elif bad == "fewer rows than volumes":
        _order(paths["order_train"], truth["order_train"][:-1])
        names = "order_train.tsv"
    else:
        out.mkdir()
        names = "already exists"

    def no_betas(*args, **kwargs):
        raise AssertionError("a beta was read before the inputs were checked")

    monkeypatch.setattr(encoding.nifti, "gather_responses", no_betas)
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
