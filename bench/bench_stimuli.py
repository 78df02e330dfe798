"""Benchmark: embedded natural-image stimuli per second on one core.

A tuning collection has tens of thousands of images, so ``generate_stimuli``
must keep up: target >= 300 images/s at size 128 on one core. BLAS is pinned
to one thread before numpy loads, and throughput is counted against the
process's CPU time (one core's work) as well as the wall clock (which on a
shared machine also counts other people's jobs).

    python bench/bench_stimuli.py            # 2000 images at 128
    python bench/bench_stimuli.py --n 5000 --size 227
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, before numpy starts its BLAS

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TARGET = 300.0  # images/s at size 128


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from features.photos import load_library
    from features.stimuli import generate_stimuli

    start = time.perf_counter()
    load_library()
    print(f"loading and preparing the source photos: {time.perf_counter() - start:.2f} s (once per process)")
    generate_stimuli(8, size=args.size, seed=args.seed)  # warm caches

    wall, cpu = time.perf_counter(), time.process_time()
    stimuli = generate_stimuli(args.n, size=args.size, seed=args.seed)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    per_cpu, per_wall = args.n / cpu, args.n / wall
    rates = stimuli.labels.mean(axis=0)
    print(f"{args.n} images at {args.size}px: cpu {cpu:.2f} s, wall {wall:.2f} s; "
          f"category base rates {rates.min():.3f} .. {rates.max():.3f}")
    ratio = per_cpu / TARGET
    print(
        f"generate_stimuli size={args.size} vs target {TARGET:.0f} img/s/core: ratio {ratio:.2f} "
        f"({per_cpu:.0f} img/s per core of CPU time, {per_wall:.0f} img/s wall) {'PASS' if ratio >= 1 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
