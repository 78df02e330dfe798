"""``p2v fit --estimate``: the fit's time and peak memory, predicted before it runs; nothing is written.

A user about to fit 9,000 images on seven layers wants to know whether this machine will do before committing an
hour to it. The estimate runs what is cheap for real and predicts the rest:

1. the inputs are checked exactly as ``p2v fit`` checks them;
2. steps 1-2 of the protocol (usable voxels, the stationarity filter) *run*, so the number of fitted voxels is
   the fit's own, and their time and memory are measured;
3. this machine's rates are measured (:func:`encoding.ridge.cost.measure_machine`, ~10-40 s) and each candidate
   space's fit is predicted from its shape, phase by phase (:func:`encoding.ridge.cost.space_cost`).

Memory is the process's resident set: the responses, the space being fitted (its kernel, the folds' bases,
two eigendecompositions side by side) and the pages of its feature file, which a memory map counts as resident
while it is read (the kernel can drop them under pressure, so that part is an upper bound).

What it does not cover is said in its output: the joint model (``--joint``) and fits on Dask.
``bench/bench_estimate.py`` measures the estimate against real fits.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from encoding.base.hardware import peak_rss_mib, resident_mib, total_memory_mib
from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM
from encoding.ridge.cost import Machine, SpaceCost, measure_machine, space_cost

GIB = 2**30


@dataclass
class SpaceEstimate:
    space: str
    n_features: int
    cost: SpaceCost
    peak_bytes: int  # of the process while this space is fitted


@dataclass
class FitEstimate:
    """What ``p2v fit`` would take: the filter as measured, every space as predicted."""

    n_train: int
    n_test: int
    n_voxels: int  # fitted: passing the stationarity filter
    filter_seconds: float
    filter_peak_bytes: int
    machine: Machine
    spaces: list[SpaceEstimate] = field(default_factory=list)
    not_covered: list[str] = field(default_factory=list)

    @property
    def seconds(self) -> float:
        return self.filter_seconds + sum(s.cost.total_seconds for s in self.spaces)

    @property
    def peak_bytes(self) -> int:
        return max([self.filter_peak_bytes] + [s.peak_bytes for s in self.spaces])

    def to_dict(self) -> dict:
        return {
            "n_train": self.n_train, "n_test": self.n_test, "n_voxels": self.n_voxels,
            "seconds": round(self.seconds, 1), "peak_gib": round(self.peak_bytes / GIB, 2),
            "filter": {"seconds": round(self.filter_seconds, 1), "peak_gib": round(self.filter_peak_bytes / GIB, 2)},
            "spaces": {s.space: {"n_features": s.n_features, "solver": s.cost.solver,
                                 "seconds": {k: round(v, 1) for k, v in s.cost.seconds.items()},
                                 "peak_gib": round(s.peak_bytes / GIB, 2),
                                 "store_gib": round(s.cost.store_bytes / GIB, 2)} for s in self.spaces},
            "machine": self.machine.to_dict(), "not_covered": self.not_covered,
        }


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def format_estimate(est: FitEstimate) -> list[str]:
    """The estimate as the lines ``p2v fit --estimate`` prints."""
    m = est.machine
    total = total_memory_mib()
    lines = [
        f"estimate for {est.n_train} training and {est.n_test} test images, {est.n_voxels} fitted voxels "
        f"(this machine measured in {m.seconds:.0f} s, {m.threads} threads: float32 products "
        f"{m.gemm_flops / 1e9:.0f} GFLOP/s, a float64 eigendecomposition of 1000 x 1000 {m.eigh_seconds:.2f} s "
        f"two side by side, growing as N^{m.eigh_exponent:.2f}; a busy machine measures slower)",
        f"  stationarity filter: {est.filter_seconds:.1f} s (run), peak {est.filter_peak_bytes / GIB:.1f} GiB",
    ]
    for s in est.spaces:
        phases = ", ".join(f"{k.replace('_', ' ')} {_duration(v)}" for k, v in s.cost.seconds.items())
        lines.append(f"  {s.space} ({s.n_features} features, {s.cost.solver}): {_duration(s.cost.total_seconds)} "
                     f"({phases}), peak {s.peak_bytes / GIB:.1f} GiB (of it {s.cost.store_bytes / GIB:.1f} GiB "
                     f"the feature file's pages)")
    of = f" of this machine's {total / 1024:.1f} GiB" if total else ""
    lines.append(f"  total: {_duration(est.seconds)}, peak resident memory {est.peak_bytes / GIB:.1f} GiB{of}")
    if total and est.peak_bytes > total * 2**20:
        lines.append("  the peak exceeds this machine's memory: fit fewer spaces at a time (--spaces), or on a "
                     "larger machine")
    lines += [f"  not in the estimate: {what}" for what in est.not_covered]
    return lines


def estimate_fit(
    study: str | Path,
    feature_stores: Sequence[str | Path],
    spaces: Sequence[str] | None = None,
    cv: int = 5,
    alphas: Sequence[float] | None = None,
    p_snr_threshold: float = 1e-3,
    p_snr_from: str = DEFAULT_P_SNR_FROM,
    device: str = "cpu",
    joint: bool = False,
    dask: bool = False,
    machine=None,
    say=print,
) -> FitEstimate:
    """Predict ``p2v fit``'s time and peak memory (see the module docstring); ``machine`` skips the measurement."""
    from p2v.fit.pipeline import check_fit_inputs, stationarity_filter

    inputs = check_fit_inputs(study, feature_stores, None, spaces, cv, alphas, None, False, joint)
    st = inputs.study
    start = time.perf_counter()
    filt = stationarity_filter(st, p_snr_threshold, say, p_snr_from)
    filter_seconds = time.perf_counter() - start
    resident = int((resident_mib() or peak_rss_mib()) * 2**20)
    if machine is None:
        say("measuring this machine ...")
        machine = measure_machine(device)
    V = len(filt.fitted)
    reps_train, reps_test = st.responses_train.shape[0], st.responses_test.shape[0]
    # mean_responses reads the fitted voxels' presentations as float32 (a temporary), and keeps the means
    responses = (st.n_train + st.n_test) * V * 4
    reading = (reps_train * st.n_train + reps_test * st.n_test) * V * 4
    filter_peak = max(int(peak_rss_mib() * 2**20), resident + reading + responses)
    est = FitEstimate(st.n_train, st.n_test, V, filter_seconds, filter_peak, machine)
    for space in inputs.candidates:
        X = inputs.owner[space].load(space)
        cost = space_cost(st.n_train, st.n_test, X.shape[1], V, machine, folds=cv, itemsize=X.dtype.itemsize,
                          n_alphas=20 if alphas is None else len(alphas))
        est.spaces.append(SpaceEstimate(space, int(X.shape[1]), cost,
                                        resident + responses + cost.peak_bytes + cost.store_bytes))
    if joint:
        est.not_covered.append("the joint model (--joint): time it on a subset of voxels")
    if dask:
        est.not_covered.append("Dask: the estimate is of a single-process fit on this machine")
    if alphas is not None and len(alphas) > 40:
        est.not_covered.append(f"{len(alphas)} alphas: the CV scores' cost grows with the alpha components, "
                               "estimated for the default grid's")
    return est
