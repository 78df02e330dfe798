"""Benchmark: ``p2v fit --estimate`` against the fit it predicts (issue 40, item 4: within 25%).

Runs the estimate in this process (it measures the machine), then the fit itself as a user runs it
(``p2v fit`` in a child process), and prints, per space and in total, the predicted and the measured time
(fit.json's ``per_space_s``) and peak resident memory (fit.json's ``per_space_peak_rss_mib``, the running peak
once each space is fitted, against the predicted running peak; the whole process's ``ru_maxrss``), with their ratios. The machine is measured just
before the fit, so a load that changes during a long fit shows up as error: the load average is printed at both
ends.

    .venv/bin/python bench/bench_estimate.py --study STUDY --features STORE [--spaces conv5,fc7] --out DIR
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import cpu_model  # noqa: E402
from p2v.fit.estimate import GIB, estimate_fit, format_estimate  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--study", required=True, type=Path)
    ap.add_argument("--features", required=True, action="append", type=Path)
    ap.add_argument("--spaces", default=None)
    ap.add_argument("--out", required=True, type=Path, help="where the fit is written (overwritten)")
    args = ap.parse_args(argv)
    spaces = args.spaces.split(",") if args.spaces else None
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    est = estimate_fit(args.study, args.features, spaces=spaces)
    print("\n".join(format_estimate(est)))
    cmd = [sys.executable, "-m", "p2v.cli", "fit", "--study", str(args.study), "--out", str(args.out), "--force"]
    cmd += [a for f in args.features for a in ("--features", str(f))] + (["--spaces", args.spaces] if spaces else [])
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    child_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    t = json.loads((args.out / "fit.json").read_text())["timings"]
    print(f"\nmeasured (load average now {os.getloadavg()[0]:.1f}):")
    print(f"{'space':8} {'predicted s':>12} {'measured s':>11} {'ratio':>6}   {'predicted GiB':>13} "
          f"{'measured GiB':>12} {'ratio':>6}")
    running = est.filter_peak_bytes  # fit.json's peaks are running ones: compare with the predicted running peak
    for s in est.spaces:
        seconds, peak = t["per_space_s"][s.space], t["per_space_peak_rss_mib"][s.space] * 2**20
        running = max(running, s.peak_bytes)
        print(f"{s.space:8} {s.cost.total_seconds:12.1f} {seconds:11.1f} {s.cost.total_seconds / seconds:6.2f}   "
              f"{running / GIB:13.2f} {peak / GIB:12.2f} {running / peak:6.2f}")
    print(f"{'filter':8} {est.filter_seconds:12.1f} {t['filter_s']:11.1f} {'(run)':>6}")
    print(f"{'total':8} {est.seconds:12.1f} {t['total_s']:11.1f} {est.seconds / t['total_s']:6.2f}   "
          f"{est.peak_bytes / GIB:13.2f} {child_peak / GIB:12.2f} {est.peak_bytes / child_peak:6.2f}"
          f"   (wall of the child with its start-up: {wall:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
