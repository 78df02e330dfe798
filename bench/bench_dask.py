"""Dask scale-out: speed-up of 2 workers over 1 on a sweep, and the scheduler's overhead per unit.

Three measurements, each printed as one summary line against its target:

1. **Sweep speed-up.** ``p2v sweep`` (:func:`p2v.sweep.run_sweep`) over
   synthetic subjects whose feature stores hold several dual-form spaces, sized
   so that the ridge work (kernels, eigendecompositions, CV over many voxels)
   dominates. Run on a LocalCluster of 1 worker process, then of 2 (one
   thread each); the workers are started and warmed up (torch imported) before
   the clock starts. Target: 2 workers at least 1.6x faster.
2. **Overhead per empty unit.** Many no-op tasks through the same scheduler:
   wall time per task. Target: at most 5 ms.
3. **Overhead per tiny unit.** One fit of small spaces cut into 64-voxel
   units, on 2 workers versus in one process: the extra wall time per unit.
   Target: at most 20 ms.

Synthetic data: random features, voxels that are noisy linear read-outs of
one space each, repeats so that the stationarity filter keeps them. Everything
is written to a temporary directory (``--keep`` keeps it).

The figures are wall-clock times on whatever machine runs this: on a shared
machine they measure the other jobs too, and the load average is printed with them.
"""
from __future__ import annotations

import argparse
import datetime
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Check, cpu_model, summary_line  # noqa: E402

SIZES = {
    # subjects, n_train, n_test, voxels, spaces, features per space
    "small": dict(subjects=2, n_train=800, n_test=80, voxels=4000, spaces=6, features=10000),
    "quick": dict(subjects=2, n_train=200, n_test=40, voxels=500, spaces=2, features=1000),
    "tiny": dict(subjects=2, n_train=120, n_test=30, voxels=256, spaces=2, features=300),
}


def make_subject(root: Path, name: str, n_train: int, n_test: int, voxels: int, spaces: int, features: int,
                 seed: int) -> tuple[Path, Path]:
    """A study and its feature store: voxels read out one space each, plus noise."""
    from encoding.study import Study, save_study
    from features.extract import images_sha256
    from features.store import write_arrays

    rng = np.random.default_rng(seed)
    n = n_train + n_test
    images = rng.integers(0, 256, size=(n, 8, 8, 3), dtype=np.uint8)
    X = {f"s{k}": rng.standard_normal((n, features), dtype=np.float32) for k in range(spaces)}
    signal = np.empty((n, voxels), dtype=np.float32)
    owner = np.arange(voxels) % spaces
    for k in range(spaces):
        cols = np.flatnonzero(owner == k)
        w = rng.standard_normal((features, len(cols)), dtype=np.float32) / np.sqrt(features)
        signal[:, cols] = X[f"s{k}"] @ w
    repeats = {"train": 2, "test": 6}

    def responses(rows, r):
        return (signal[rows][None] + rng.standard_normal((r, len(rows), voxels), dtype=np.float32)).astype(np.float32)

    study = Study(
        name=f"bench-{name}", subject=name, rois=["V1"],
        stimuli_train=images[:n_train], stimuli_test=images[n_train:],
        responses_train=responses(np.arange(n_train), repeats["train"]),
        responses_test=responses(np.arange(n_train, n), repeats["test"]),
        voxels={"voxel": np.arange(voxels), "roi": np.array(["V1"] * voxels, dtype=object),
                "x": np.zeros(voxels), "y": np.zeros(voxels)},
    )
    study_dir = save_study(study, root / name / "S")
    store_dir = root / name / "F"
    manifest = {
        "model": "synthetic", "layers": list(X), "nodes": None, "weights": {"kind": "random", "seed": seed},
        "preprocessing": {"bench": "bench_dask"}, "images_sha256": images_sha256([images[:n_train], images[n_train:]]),
        "n_train": n_train, "n_test": n_test, "dtype": "float32", "fast": False,
    }
    write_arrays(store_dir, X, manifest, note="synthetic features for bench/bench_dask.py")
    return study_dir, store_dir


def write_plan(root: Path, subjects: list[str], out: Path) -> Path:
    lines = [f'out = "{out}"', ""]
    for s in subjects:
        lines += ["[[subjects]]", f'name = "{s}"', f'study = "{root / s / "S"}"', ""]
    lines += ["[[models]]", 'name = "synthetic"', 'model = "synthetic"', f'store = "{root}/{{subject}}/F"', "",
              "[report]", "n_bootstrap = 100", ""]
    plan = root / f"plan-{out.name}.toml"
    plan.write_text("\n".join(lines))
    return plan


def _warm() -> int:
    import torch  # noqa: F401 - the first task of a fresh worker pays for this import

    import p2v.fit.distributed  # noqa: F401
    import encoding.ridge  # noqa: F401

    return os.getpid()


def _cpu_seconds() -> float:
    """CPU time (user + system) of this worker process so far."""
    times = os.times()
    return times.user + times.system


def _noop(i: int) -> int:
    return i


def start_cluster(n_workers: int):
    import distributed

    cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
    client = distributed.Client(cluster)
    client.run(_warm)
    return cluster, client


def time_sweep(root: Path, subjects: list[str], n_workers: int) -> tuple[float, float, float, object]:
    """Wall time of the sweep, its tasks' wall time and the workers' CPU time (both summed over workers), its result.

    The work is the same for 1 and 2 workers (equal CPU time). When the machine
    gives 2 workers no more CPU than 1 (other jobs, or the kernel's per-session
    fair share), the tasks' summed wall time grows with the worker count
    instead of the sweep's wall time falling: the figures show which.
    """
    import distributed

    from p2v.sweep import run_sweep

    out = root / f"sweep-{n_workers}w"
    plan = write_plan(root, subjects, out)
    cluster, client = start_cluster(n_workers)
    try:
        cpu_before = client.run(_cpu_seconds)
        with distributed.get_task_stream(client) as stream:
            start = time.perf_counter()
            result = run_sweep(plan, client=client, progress=False, verbose=False)
            seconds = time.perf_counter() - start
        cpu = sum(client.run(_cpu_seconds).values()) - sum(cpu_before.values())
        compute = sum(s["stop"] - s["start"] for rec in stream.data for s in rec["startstops"]
                      if s["action"] == "compute")
    finally:
        client.close()
        cluster.close()
    if result.failed:
        raise RuntimeError(f"sweep on {n_workers} worker(s) failed: {result.failed}")
    return seconds, compute, cpu, result


def append_under(text: str, heading: str, section: str) -> str:
    """``text`` with ``section`` added at the end of the part under ``heading`` (made at the end if missing)."""
    lines = text.rstrip("\n").split("\n")
    if heading not in lines:
        return "\n".join(lines) + f"\n\n{heading}\n\n{section}"
    start = lines.index(heading)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    body = "\n".join(lines[:end]).rstrip("\n") + "\n\n" + section
    rest = "\n".join(lines[end:])
    return body + ("\n" + rest + "\n" if rest else "")


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="small")
    parser.add_argument("--noop-tasks", type=int, default=400)
    parser.add_argument("--results", type=Path, default=None, help="append the figures to this Markdown file")
    parser.add_argument("--keep", action="store_true", help="keep the temporary data")
    args = parser.parse_args(argv)

    from p2v.fit.pipeline import fit_study
    from encoding.base.tsv import read_tsv

    size = SIZES[args.size]
    root = Path(tempfile.mkdtemp(prefix="p2v-bench-dask-"))
    load_start = load()
    lines = []
    try:
        subjects = [f"sub{k + 1:02d}" for k in range(size["subjects"])]
        for k, s in enumerate(subjects):
            make_subject(root, s, size["n_train"], size["n_test"], size["voxels"], size["spaces"],
                         size["features"], seed=k)
        header = (f"--size {args.size}: {size['subjects']} subjects x {size['spaces']} spaces of "
                  f"{size['features']} features, {size['n_train']} + {size['n_test']} images, {size['voxels']} voxels")

        # 1. Sweep speed-up
        t1, c1, cpu1, r1 = time_sweep(root, subjects, 1)
        t2, c2, cpu2, r2 = time_sweep(root, subjects, 2)
        for s in subjects:  # same result either way (1e-6: the bar of tests/test_distributed.py)
            a = read_tsv(root / "sweep-1w" / "fits" / s / "synthetic" / "voxels.tsv")
            b = read_tsv(root / "sweep-2w" / "fits" / s / "synthetic" / "voxels.tsv")
            assert np.array_equal(a["alpha"], b["alpha"], equal_nan=True)
            assert np.nanmax(np.abs(a["test_r"] - b["test_r"])) <= 1e-6
        n_units = sum(o.status == "done" for o in r2.outcomes)
        lines.append(summary_line("dask sweep, 2 workers vs 1", [Check("speed-up", t1 / t2, 1.6, fmt=".2f")],
                                  f"{n_units} fits; 1 worker {t1:.1f} s, 2 workers {t2:.1f} s; summed over "
                                  f"workers, task wall time {c1:.1f} s and {c2:.1f} s, worker CPU time "
                                  f"{cpu1:.1f} s and {cpu2:.1f} s"))

        # 2. Empty units, and 3. tiny units, on one 2-worker cluster
        cluster, client = start_cluster(2)
        try:
            client.gather(client.map(_noop, range(20), pure=False))  # warm the comms
            start = time.perf_counter()
            client.gather(client.map(_noop, range(args.noop_tasks), pure=False))
            per_noop = (time.perf_counter() - start) / args.noop_tasks
            lines.append(summary_line("dask empty unit", [Check("ms per task", 1e3 * per_noop, 5, False, ".2f")],
                                      f"{args.noop_tasks} no-op tasks on 2 workers"))

            tiny = SIZES["tiny"]
            study, store = make_subject(root / "tiny", "t", tiny["n_train"], tiny["n_test"], tiny["voxels"],
                                        tiny["spaces"], tiny["features"], seed=99)
            from p2v.fit import distributed as dd

            # the unit count of the fit below: per space bases, sums, info, and 2 per 64-voxel batch
            start = time.perf_counter()
            fit_study(study, [store], root / "tiny" / "FIT1", verbose=False)
            single = time.perf_counter() - start
            start = time.perf_counter()
            fit_study(study, [store], root / "tiny" / "FIT2", verbose=False, client=client)
            on_dask = time.perf_counter() - start
            n_fitted = int(np.sum(read_tsv(root / "tiny" / "FIT2" / "voxels.tsv")["stationary"] == True))  # noqa: E712
            batches = -(-n_fitted // dd.default_voxel_batch(n_fitted, 2))
            units = tiny["spaces"] * (3 + 2 * batches)
            per_unit = (on_dask - single) / units
            lines.append(summary_line("dask tiny unit", [Check("ms extra per unit", 1e3 * per_unit, 20, False, ".1f")],
                                      f"fit of {tiny['spaces']} x {tiny['features']} features, {n_fitted} voxels: "
                                      f"{units} units, {on_dask:.2f} s on 2 workers vs {single:.2f} s in one process"))
        finally:
            client.close()
            cluster.close()
    finally:
        if args.keep:
            print(f"data kept in {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
    load_end = load()
    machine = (f"{cpu_model()}, {os.cpu_count()} CPUs; load average {load_start} at start, {load_end} at end"
               + (" (shared machine: the timings include other jobs)" if float(load_start.split("/")[0]) > 1 else ""))
    print(header)
    print(machine)
    for line in lines:
        print(line)
    if args.results is not None:
        stamp = datetime.datetime.now().isoformat(timespec="minutes")
        text = args.results.read_text() if args.results.exists() else "# Benchmark results\n"
        args.results.write_text(append_under(text, "## Dask", f"### {stamp}  {header}\n\n{machine}\n\n"
                                             + "\n".join(lines) + "\n"))
    return 0 if all(line.startswith("PASS") for line in lines) else 1


if __name__ == "__main__":
    sys.exit(main())
