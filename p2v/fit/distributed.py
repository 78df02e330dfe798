"""One fit on Dask: (study, feature space, voxel batch) units of work, one result.

The single-process fit (:func:`encoding.model.best_space.fit_candidate_spaces`, through
:class:`encoding.ridge.RidgeCV`) runs, per space: z-scoring and the kernel, the
fold bases, CV scores for every alpha, the alpha choice, the refit and the test
prediction. Here the same functional core of :mod:`encoding.ridge` is split
into tasks, so that the spaces of a fit, and the voxels of a space, run on
several workers:

1. :func:`build_space` (one task per space) reads the space's features from its
   feature store *by path* (a memory map on shared storage, never through the
   scheduler) and returns :class:`SpaceBases`: the fold bases, the refit basis
   and the test-side factor. It is computed once; the space's voxel-batch tasks
   take its future, so the scheduler runs them where the bases are held.
2. :func:`cv_batch` (one task per voxel batch) reads the batch's responses from
   the study by path and returns :class:`BatchScores`, the fold-mean CV r of
   every alpha, (A, V_batch).
3. :func:`score_sums` adds a space's batch scores over voxels, per alpha. A
   shared alpha needs every voxel's scores; only these A numbers per space come
   back to the client, which chooses as ``RidgeCV`` does (the best mean over
   voxels). A per-voxel alpha is chosen inside each batch.
4. :func:`refit_batch` refits the batch's voxels at their alpha, predicts the
   test images and returns :class:`BatchFit` (alpha, CV r and test r per voxel).

:func:`fit_spaces` drives the graph and assembles the same
:class:`encoding.model.best_space.ModelFit` as the single-process path; ``fit_study(...,
client=...)`` writes it into the same fit directory.

Devices: every task runs on ``device`` of the worker it lands on. With GPUs,
start one worker process per GPU, each seeing its own (``CUDA_VISIBLE_DEVICES``),
and pass ``device="cuda"``; ``resources={"GPU": 1}`` keeps the tasks to workers
started with ``--resources GPU=1`` on a mixed cluster (docs/scale_out.md).

Over 400 lines: one Dask graph, its units of work and the driver that submits them.
"""
from __future__ import annotations

import contextlib
import math
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np
import torch

# The workers' imports, at the top: a Dask worker's threads each importing these on first use raced (an
# ImportError 'partially initialized module encoding.ridge.bases' under load); unpickling a task imports this
# module once, under its own import lock, and with it all of these
from encoding.base.errors import InputError
from encoding.model.best_space import SpaceFit, select_best_space
from encoding.ridge import default_alphas, kfold_splits
from encoding.ridge.bases import fitted_bases
from encoding.ridge.estimator import column_means, intercept, new_data_factor, predict_batched
from encoding.ridge.kernels import compute_dtype
from encoding.ridge.scores import cv_scores, most_regularised, refit, select_alphas, tie_tolerance
from encoding.stats import pearson_r
from features.store import open_store

#: Fewest voxels in a batch: below this a task's scheduling overhead (~ms) outweighs its work.
MIN_VOXEL_BATCH = 64


def _require_distributed():
    try:
        import distributed
    except ImportError:  # pragma: no cover - depends on the environment
        raise InputError("Dask is not installed: pip install 'pixels2voxels[dask]' (dask[distributed])") from None
    return distributed


@contextlib.contextmanager
def dask_client(client=None, scheduler: str | None = None, workers: int | None = None) -> Iterator:
    """The Dask client to run on: ``client`` as given, one connected to ``scheduler``,
    or a :class:`distributed.LocalCluster` of ``workers`` processes (one thread each).

    A client made here is closed on exit (and its LocalCluster shut down); a
    given client is left open.
    """
    given = sum(x is not None for x in (client, scheduler, workers))
    if given != 1:
        raise InputError("give exactly one of a Dask client, a scheduler address (--scheduler) or a worker count (--workers)")
    if client is not None:
        yield client
        return
    distributed = _require_distributed()
    if scheduler is not None:
        try:
            connected = distributed.Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the Dask scheduler at {scheduler} ({exc})") from None
        with connected:
            yield connected
        return
    if int(workers) < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    # One thread per process: each task's torch work is single-threaded (the
    # nanny sets OMP_NUM_THREADS=1), and processes sidestep the GIL
    with distributed.LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as local:
        yield local


# ---------------------------------------------------------------- units of work


@dataclass(frozen=True)
class SpaceUnit:
    """What a worker needs to build one space's bases: paths and settings, no data."""

    store: str  # feature store directory, on storage the workers share
    space: str
    n_train: int
    cv: int = 5
    solver: str = "auto"
    chunk_size: int | None = 8192
    device: str = "cpu"


@dataclass(frozen=True)
class VoxelBatch:
    """Voxels ``voxels`` of the study at ``study``; ``start`` is the batch's first position among the fitted voxels."""

    study: str
    voxels: np.ndarray  # (V_batch,) int, indices into the study's voxels
    start: int
    n_voxels: int  # voxels of the whole fit: the ridge orders its sums by it, not by the batch


@dataclass
class SpaceBases:
    """One space, ready for any voxel batch: the ridge of every fold, the refit, the test factor.

    Attributes
    ----------
    folds : list of SpectralBasis
        One per CV fold (:func:`encoding.ridge.dual_bases` or ``primal_bases``).
    full : SpectralBasis
        The refit on all training rows.
    offset : Tensor of shape (n,) or (p,)
        Training mean of the kernel's rows (dual) or of ``Xz`` (primal): what
        the rounded centring leaves over goes into the intercept, as in ``RidgeCV``.
    test_left : Tensor of shape (n_test, n) or (n_test, p)
        ``Z(X_test) Z(X_train)^T`` (dual) or ``Z(X_test)`` (primal): test
        predictions are ``test_left @ weights``.
    """

    space: str
    solver: str
    n_features: int
    dtype: object  # torch dtype of the computations
    device: str
    folds: list
    full: object
    offset: object
    test_left: object
    seconds: float


@dataclass
class BatchScores:
    """Fold-mean CV Pearson r of one voxel batch, for every alpha."""

    start: int
    mean_scores: np.ndarray  # (A, V_batch) float64
    seconds: float


@dataclass
class BatchFit:
    """One voxel batch of one space, refitted at its alpha."""

    start: int
    alpha_index: np.ndarray  # (V_batch,) index into the alpha grid
    cv_r: np.ndarray  # (V_batch,) mean CV r at that alpha
    test_r: np.ndarray  # (V_batch,) Pearson r with the repeat-averaged test responses
    seconds: float


def _responses(study: str, split: str, voxels: np.ndarray) -> np.ndarray:
    """Repeat-averaged responses (N, V_batch) of ``voxels``, read from the study's memory map.

    Only the responses file is opened: the client validated the study, and a
    batch must not pay for reading its tables. The average is the pipeline's
    (float32, over repeats), so each voxel's values are those of a single-process fit.
    """
    R = np.load(Path(study) / f"responses_{split}.npy", mmap_mode="r")
    return np.asarray(R[:, :, voxels], dtype=np.float32).mean(0)


def _column_means(Y: np.ndarray) -> np.ndarray:
    """The ridge's target means (:func:`encoding.ridge.column_means`), its error as the pipeline's."""
    try:
        return column_means(Y)
    except ValueError:
        raise InputError("responses have non-finite values (the pipeline excludes such voxels before fitting)") from None


def build_space(unit: SpaceUnit) -> SpaceBases:
    """Z-score the space's training features, form the kernel (or ``Xz``) and the bases of every fold.

    :func:`encoding.ridge.fitted_bases`, as :meth:`encoding.ridge.RidgeCV.fit`
    calls it, plus the test-side factor of its ``predict``.
    """
    start = time.perf_counter()
    X = open_store(unit.store).load(unit.space)
    X_train, X_test = X[: unit.n_train], X[unit.n_train:]
    n, p = X_train.shape
    common = dict(device=torch.device(unit.device), dtype=compute_dtype(X.dtype))
    fb = fitted_bases(X_train, kfold_splits(n, unit.cv), unit.solver, unit.chunk_size, progress=False, **common)
    try:  # test z-scores are clipped where RidgeCV clips them (its z_bound_)
        test_left = new_data_factor(X_test, fb.solver, X_train, fb.mean, fb.scale, float(np.sqrt(n)), unit.chunk_size,
                                    **common)
    except ValueError:
        raise InputError(f"test-image features of space {unit.space!r} have non-finite values", unit.store) from None
    return SpaceBases(unit.space, fb.solver, int(p), common["dtype"], unit.device, fb.folds, fb.full, fb.offset,
                      test_left, time.perf_counter() - start)


def cv_batch(bases: SpaceBases, batch: VoxelBatch, alphas: np.ndarray, scoring: str = "r") -> BatchScores:
    """Fold-mean CV score (A, V_batch) of one voxel batch (:func:`encoding.ridge.cv_scores`; ``scoring`` r or r2)."""
    start = time.perf_counter()
    Y = _responses(batch.study, "train", batch.voxels)
    # the whole batch in one product, as RidgeCV does with voxel_batch set to this batch's size
    cv = cv_scores(bases.folds, Y, alphas, y_mean=_column_means(Y), voxel_batch=len(batch.voxels),
                   n_targets=batch.n_voxels, device=bases.device, dtype=bases.dtype, progress=False, scoring=scoring)
    return BatchScores(batch.start, cv.scores.mean(0), time.perf_counter() - start)


def score_sums(*batches: BatchScores) -> np.ndarray:
    """Per-alpha sums over the voxels of a space's batches, (A,): all a shared alpha needs."""
    return np.sum([b.mean_scores.sum(1) for b in batches], axis=0)


def refit_batch(bases: SpaceBases, batch: VoxelBatch, scores: BatchScores, alphas: np.ndarray,
                shared_index: int | None) -> BatchFit:
    """Refit a batch at its alpha (``shared_index``, or each voxel's best when None); score it on test."""
    start = time.perf_counter()
    V = scores.mean_scores.shape[1]
    if shared_index is None:  # RidgeCV's rule, ties included
        index = select_alphas(scores.mean_scores, alphas, per_voxel=True, tol=tie_tolerance(bases.dtype)).index
    else:
        index = np.full(V, int(shared_index))
    Y = _responses(batch.study, "train", batch.voxels)
    y_mean = _column_means(Y)
    weights = refit(bases.full, Y, alphas, index, shared=shared_index is not None, y_mean=y_mean,
                    voxel_batch=len(batch.voxels), n_targets=batch.n_voxels, device=bases.device, dtype=bases.dtype)
    pred = predict_batched(bases.test_left, weights, len(batch.voxels), device=bases.device, dtype=bases.dtype)
    pred = pred + intercept(y_mean, bases.offset, weights).astype(pred.dtype)
    test_r = pearson_r(pred, _responses(batch.study, "test", batch.voxels))
    return BatchFit(batch.start, index, scores.mean_scores[index, np.arange(V)],
                    np.asarray(test_r, dtype=np.float64), time.perf_counter() - start)


# ---------------------------------------------------------------- the graph


@dataclass
class SpaceInfo:
    """What the client keeps of a space's bases (they stay on the workers)."""

    solver: str
    n_features: int
    seconds: float


def _describe_space(bases: SpaceBases) -> SpaceInfo:
    return SpaceInfo(bases.solver, bases.n_features, bases.seconds)


def default_voxel_batch(n_voxels: int, n_workers: int) -> int:
    """Voxels per batch: a space's voxels spread over the workers, at least :data:`MIN_VOXEL_BATCH`."""
    return max(MIN_VOXEL_BATCH, math.ceil(n_voxels / max(1, n_workers)))


def n_workers(client) -> int:
    """Workers the scheduler knows now (at least 1)."""
    return max(1, len(client.scheduler_info(n_workers=-1)["workers"]))


def fit_spaces(
    client,
    study: str | Path,
    stores: Mapping[str, str | Path],
    voxels: np.ndarray,
    alphas=None,
    cv: int = 5,
    alpha_per_voxel: bool = False,
    p_threshold: float = 1e-3,
    device: str = "cpu",
    voxel_batch: int | None = None,
    solver: str = "auto",
    chunk_size: int | None = 8192,
    resources: Mapping[str, float] | None = None,
    progress: bool | None = None,
    scoring: str = "r",
):
    """Fit every candidate space on a Dask cluster and select the best per voxel.

    Parameters
    ----------
    client : distributed.Client
    study : path
        Study directory, on storage the workers share.
    stores : mapping of str to path
        Candidate space -> the feature store holding it, in candidate order.
    voxels : array of int
        The study's voxels to fit (those passing the stationarity filter).
    alphas, cv, alpha_per_voxel, p_threshold, device, scoring
        As in :func:`p2v.fit.pipeline.fit_study`.
    voxel_batch : int, optional
        Voxels per unit (default :func:`default_voxel_batch` for the cluster's workers).
    solver, chunk_size
        As in :class:`encoding.ridge.RidgeCV`.
    resources : mapping, optional
        Dask worker resources every task needs, e.g. ``{"GPU": 1}``.
    progress : bool, optional
        tqdm bar over the units (None: only on a terminal).

    Returns
    -------
    ModelFit
        What :func:`encoding.model.best_space.fit_candidate_spaces` gives in one process.
    """
    study = str(Path(study).resolve())
    voxels = np.asarray(voxels, dtype=np.int64)
    if voxels.size == 0:
        raise InputError("no voxels to fit")
    n_test = int(np.load(Path(study) / "responses_test.npy", mmap_mode="r").shape[1])
    grid = default_alphas() if alphas is None else np.asarray(alphas, dtype=np.float64)
    size = int(voxel_batch or default_voxel_batch(len(voxels), n_workers(client)))
    batches = [VoxelBatch(study, voxels[s: s + size], s, len(voxels)) for s in range(0, len(voxels), size)]
    graph = _Graph(client, resources, scoring)
    for space, store in stores.items():
        graph.submit_space(SpaceUnit(str(Path(store).resolve()), space, _n_train(study), cv, solver, chunk_size, device),
                           batches, grid)
    info, fits = graph.run(batches, grid, alpha_per_voxel, progress)
    per_space = {space: _space_fit(space, fits[space], info[space], grid, alpha_per_voxel) for space in stores}
    return select_best_space(per_space, n_test=n_test, p_threshold=p_threshold)


def _n_train(study: str) -> int:
    return int(np.load(Path(study) / "responses_train.npy", mmap_mode="r").shape[1])


class _Graph:
    """The futures of a fit: per space its bases, CV batches, score sums and summary; refits once the sums are in."""

    def __init__(self, client, resources, scoring: str = "r"):
        self.client = client
        self.scoring = scoring
        self.token = uuid.uuid4().hex[:8]
        self.extra = {"resources": dict(resources)} if resources else {}
        self.held: dict[str, list] = {}  # space -> its futures, released once the space is done
        self.kinds: dict[str, tuple[str, str, int]] = {}  # future key -> (kind, space, batch)
        self.bases, self.scores = {}, {}

    def submit(self, kind, space, i, fn, *args, light=False):
        future = self.client.submit(fn, *args, key=f"p2v-{kind}-{space}-{i}-{self.token}", pure=False,
                                    **({} if light else self.extra))
        self.kinds[future.key] = (kind, space, i)
        self.held.setdefault(space, []).append(future)
        return future

    def submit_space(self, unit: SpaceUnit, batches: list[VoxelBatch], grid: np.ndarray) -> None:
        space = unit.space
        self.bases[space] = self.submit("bases", space, 0, build_space, unit)
        self.scores[space] = [self.submit("cv", space, i, cv_batch, self.bases[space], b, grid,
                                          self.scoring)
                              for i, b in enumerate(batches)]
        # reductions run on the cluster: the client receives A numbers and a summary per space
        self.submit("sums", space, 0, score_sums, *self.scores[space], light=True)
        self.submit("info", space, 0, _describe_space, self.bases[space], light=True)

    def run(self, batches, grid, alpha_per_voxel: bool, progress) -> tuple[dict[str, SpaceInfo], dict[str, list[BatchFit]]]:
        """Gather results as they complete; submit a space's refits when its score sums arrive."""
        from tqdm.auto import tqdm

        distributed = _require_distributed()
        spaces = list(self.held)
        info: dict[str, SpaceInfo] = {}
        fits: dict[str, list[BatchFit]] = {space: [] for space in spaces}
        bar = tqdm(total=len(spaces) * (3 + 2 * len(batches)), desc="fit on dask", unit="unit",
                   disable=None if progress is None else not progress, leave=False)
        queue = distributed.as_completed([f for fs in self.held.values() for f in fs])
        try:
            for future in queue:
                kind, space, _ = self.kinds[future.key]
                result = future.result()  # raises a task's exception here
                bar.update(1)
                if kind == "info":
                    info[space] = result
                elif kind == "sums":
                    shared = None if alpha_per_voxel else _shared_index(result, grid, batches[0].n_voxels)
                    for i, b in enumerate(batches):
                        queue.add(self.submit("refit", space, i, refit_batch, self.bases[space], b,
                                              self.scores[space][i], grid, shared))
                elif kind == "refit":
                    fits[space].append(result)
                    if len(fits[space]) == len(batches):  # done: the workers may drop the space's bases
                        del self.held[space], self.bases[space], self.scores[space]
        except BaseException:
            self.client.cancel([f for fs in self.held.values() for f in fs])
            raise
        finally:
            bar.close()
        return info, fits


def _shared_index(score_sums: np.ndarray, grid: np.ndarray, n_voxels: int) -> int:
    """RidgeCV's shared alpha: the best voxel-mean score, ties to the larger alpha (float32's epsilon: stores hold
    float32 or float16 features, fitted in float32)."""
    return int(most_regularised((score_sums / n_voxels)[:, None], -grid, tie_tolerance(torch.float32))[0])


def _space_fit(space: str, fits: list[BatchFit], info: SpaceInfo, grid: np.ndarray, alpha_per_voxel: bool):
    """One space's batches, in voxel order, as the single-process :class:`encoding.model.best_space.SpaceFit`."""
    parts = sorted(fits, key=lambda f: f.start)
    chosen = grid[np.concatenate([f.alpha_index for f in parts])]
    return SpaceFit(
        name=space,
        alpha=chosen if alpha_per_voxel else float(chosen[0]),
        cv_r=np.concatenate([f.cv_r for f in parts]),
        test_r=np.concatenate([f.test_r for f in parts]),
        n_features=info.n_features,
        solver=info.solver,
        seconds=info.seconds + sum(f.seconds for f in parts),
        cv_path="folds",  # a distributed fit scores its voxel batches on the folds' bases
    )
