"""One fit on a Dask LocalCluster (2 worker processes) gives the single-process fit directory."""
from __future__ import annotations

import contextlib
import json
import shutil

import distributed  # the test extra has it: missing, this module fails rather than skips
import numpy as np
import pytest

from p2v.cli import main
from p2v.fit.distributed import default_voxel_batch, fit_spaces
from encoding.base.errors import InputError
from encoding.model.best_space import fit_candidate_spaces
from p2v.fit.pipeline import fit_study
from encoding.study import load_study
from encoding.base.tsv import read_tsv

SPACES = ["conv5", "fc6", "fc7", "gabor", "categories"]


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as c:
        yield c


@contextlib.contextmanager
def one_torch_thread():
    """The workers' thread count (their nanny sets OMP_NUM_THREADS=1): float32 BLAS
    reductions depend on it, so the reference runs with the same."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def assert_same_fit(reference, candidate):
    """voxels.tsv of two fit directories with the same voxel batches: identical, every column.

    With the same batches both engines compute the same sums in the same order
    (RidgeCV's voxel_batch; one torch thread in both), so no tolerance is needed.
    """
    a, b = read_tsv(reference / "voxels.tsv"), read_tsv(candidate / "voxels.tsv")
    assert list(a) == list(b)
    for column in a:
        np.testing.assert_array_equal(b[column], a[column], err_msg=column)
    meta_a, meta_b = (json.loads((d / "fit.json").read_text()) for d in (reference, candidate))
    assert meta_b["alphas"] == meta_a["alphas"] and meta_b["solver"] == meta_a["solver"]
    return meta_a, meta_b


def test_dask_fit_directory_equals_single_process(tiny_job, client, tmp_path):
    stores = [tiny_job.alexnet, tiny_job.gabor, tiny_job.categories]
    batch = 64  # two ragged tasks per space on the tiny study's fitted voxels
    with one_torch_thread():
        fit_study(tiny_job.study, stores, tmp_path / "single", spaces=SPACES, verbose=False, voxel_batch=batch)
    fit_study(tiny_job.study, stores, tmp_path / "dask", spaces=SPACES, verbose=False, client=client, voxel_batch=batch)
    single, dask = assert_same_fit(tmp_path / "single", tmp_path / "dask")
    assert single["engine"] == "single-process" and dask["engine"] == "dask"
    # both solvers are exercised: 19 categories < 240 images (primal), conv5 (dual)
    assert dask["solver"]["categories"] == "primal" and dask["solver"]["conv5"] == "dual"
    assert (tmp_path / "dask" / "test_r.nii.gz").is_file()


@pytest.mark.parametrize("per_voxel", [False, True])
def test_ragged_voxel_batches_choose_the_alphas_of_one_process(tiny_job, client, per_voxel):
    """17-voxel batches (the last one short): a shared alpha still comes from every voxel's scores."""
    study = load_study(tiny_job.study)
    from encoding.reliability.measures import p_snr

    fitted = np.flatnonzero(p_snr(np.asarray(study.responses_train)) < 1e-3)
    assert len(fitted) % 17 and len(fitted) > 5 * 17
    owner = {"gabor": tiny_job.gabor, "categories": tiny_job.categories}
    from features.store import open_store

    def loader(space):
        X = open_store(owner[space]).load(space)
        return lambda: (X[: study.n_train], X[study.n_train:])

    Y_train = np.asarray(study.responses_train[:, :, fitted], dtype=np.float32).mean(0)
    Y_test = np.asarray(study.responses_test[:, :, fitted], dtype=np.float32).mean(0)
    with one_torch_thread():  # the same 17-voxel products in one process: the same sums in the same order
        reference = fit_candidate_spaces({s: loader(s) for s in owner}, Y_train, Y_test, alpha_per_voxel=per_voxel,
                                         voxel_batch=17)
    model = fit_spaces(client, tiny_job.study, owner, fitted, alpha_per_voxel=per_voxel, voxel_batch=17,
                       progress=False)
    for space in owner:
        ref, got = reference.per_space[space], model.per_space[space]
        if per_voxel:
            assert np.ndim(got.alpha) == 1 and len(np.unique(ref.alpha)) > 1  # the voxels do differ
            np.testing.assert_array_equal(got.alpha, ref.alpha)
        else:
            assert isinstance(got.alpha, float) and got.alpha == ref.alpha
        np.testing.assert_array_equal(got.cv_r, ref.cv_r)
        np.testing.assert_array_equal(got.test_r, ref.test_r)
        assert got.solver == ref.solver and got.n_features == ref.n_features
    np.testing.assert_array_equal(model.best_space, reference.best_space)
    np.testing.assert_array_equal(model.significant, reference.significant)


def test_cli_fit_on_a_scheduler(tiny_job, client, tmp_path):
    args = ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.categories), "--voxel-batch", "50"]
    with one_torch_thread():
        assert main(args + ["--out", str(tmp_path / "single")]) == 0
    assert main(args + ["--scheduler", client.scheduler.address, "--out", str(tmp_path / "dask")]) == 0
    assert_same_fit(tmp_path / "single", tmp_path / "dask")
    assert main(args + ["--workers", "0", "--out", str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists()
    with pytest.raises(SystemExit):  # one engine at a time
        main(args + ["--workers", "2", "--scheduler", client.scheduler.address, "--out", str(tmp_path / "x")])


def test_a_task_error_reaches_the_caller(tiny_job, client, tmp_path):
    """Non-finite test features fail the space's task on a worker: InputError here, no fit directory."""
    bad = tmp_path / "F_bad"
    shutil.copytree(tiny_job.categories, bad)
    study = load_study(tiny_job.study)
    X = np.load(bad / "categories.npy", mmap_mode="r+")
    X[study.n_train + 3, 0] = np.nan
    X.flush()
    del X
    with pytest.raises(InputError, match="non-finite"):
        fit_study(tiny_job.study, [bad], tmp_path / "FIT", verbose=False, client=client)
    assert not (tmp_path / "FIT").exists()


def test_default_voxel_batch_spreads_a_space_over_the_workers():
    assert default_voxel_batch(10_000, 4) == 2500
    assert default_voxel_batch(100, 8) == 64  # never below the size that pays for a task
    assert default_voxel_batch(5, 1) == 64
