"""Benchmark: voxel tuning against raw feature extraction (issue "Performance", part 4).

Tuning streams a collection through the extractor that made a fit's store and
through the chosen voxels' ridge models, keeping a running top-k and bottom-k.
Its cost over raw extraction is what the voxel models and the bookkeeping add;
its memory must not grow with the collection.

The job: ``p2v simulate --preset tiny``, ``p2v extract --model alexnet``
(seeded random weights), ``p2v fit``, then ``p2v tuning`` on the embedded
collection at two sizes (small: 256 and 2,560 images; paper: 2,000 and
20,000). Each run is its own process, so its peak RSS is its own:

* tuning: ``run_tuning`` (images/s as it reports: the streaming loop only);
* raw extraction: the same collection, batch size and extractor (rebuilt
  from the same store manifest), features computed and dropped.

Targets: tuning images/s within 15% of raw extraction at each size; peak RSS
at the larger size within 10% of the smaller.

    .venv/bin/python bench/bench_tuning.py [--size small|paper]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import Check, cpu_model, summary_line  # noqa: E402

SIZES = {"small": (256, 2560), "paper": (2000, 20000)}
BATCH = 64


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child_tuning(fit: Path, n: int, out: Path) -> dict:
    from p2v.tuning import run_tuning

    run_tuning(fit, out, n_images=n, batch_size=BATCH)
    info = json.loads((out / "tuning.json").read_text())
    return {"images_per_second": info["images_per_second"], "peak_rss_mb": peak_rss_mb(), "voxels": len(info["voxels"])}


def child_raw(fit: Path, n: int) -> dict:
    """The collection through the rebuilt extractor, batch by batch, features dropped."""
    from features.store import open_store

    from encoding.fit import load_fit
    from encoding.study import load_study
    from features.collections import open_collection
    from features.rebuild import rebuild_source

    fit_dir = load_fit(fit)
    study = load_study(fit_dir.meta["study"])
    size = tuple(int(s) for s in study.stimuli_train.shape[1:3])
    coll = open_collection("embedded", n, size, 0)
    streams = []
    for entry in fit_dir.meta["stores"]:
        store = open_store(Path(entry["path"]))
        streams.append(rebuild_source(store, list(store.spaces), "cpu", size[0], coll.label_names))
    start = time.perf_counter()
    for first in range(0, coll.n, BATCH):
        images, labels = coll.batch(first, min(first + BATCH, coll.n))
        for stream in streams:
            features = stream.features(images, labels, "cpu")
            del features
    seconds = time.perf_counter() - start
    return {"images_per_second": coll.n / seconds, "peak_rss_mb": peak_rss_mb(), "n": int(coll.n)}


def run_child(kind: str, fit: Path, n: int, out: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--fit", str(fit), "--n", str(n), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{kind} run failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def build_fit(root: Path) -> Path:
    from p2v.cli import main

    study, store, fit = root / "S", root / "F_alexnet", root / "FIT"
    for argv in (
        ["simulate", "--preset", "tiny", "--seed", "0", "--out", str(study)],
        ["extract", "--study", str(study), "--model", "alexnet", "--weights", "random", "--out", str(store)],
        ["fit", "--study", str(study), "--features", str(store), "--out", str(fit)],
    ):
        if main(argv) != 0:
            raise SystemExit(f"p2v {' '.join(argv)} failed")
    return fit


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="small")
    ap.add_argument("--child", choices=["tuning", "raw"], help=argparse.SUPPRESS)
    ap.add_argument("--fit", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        os.environ.setdefault("TQDM_DISABLE", "1")
        result = child_tuning(a.fit, a.n, a.out) if a.child == "tuning" else child_raw(a.fit, a.n)
        print(json.dumps(result))
        return 0

    small, large = SIZES[a.size]
    print(f"bench_tuning --size {a.size}: {cpu_model()}, load average {os.getloadavg()[0]:.1f} at start", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_tuning_") as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        fit = build_fit(root)
        print(f"study, AlexNet store (random weights) and fit built in {time.perf_counter() - t:.0f} s", flush=True)
        results = {}
        for n in (small, large):
            # raw first, then tuning, then raw again: a drifting machine load shows as two raw figures
            raw1 = run_child("raw", fit, n, root / f"unused_{n}")
            tun = run_child("tuning", fit, n, root / f"tuning_{n}")
            raw2 = run_child("raw", fit, n, root / f"unused_{n}")
            results[n] = (raw1, tun, raw2)
            print(f"{n} images: raw extraction {raw1['images_per_second']:.1f} / {raw2['images_per_second']:.1f} img/s "
                  f"(peak RSS {raw1['peak_rss_mb']:.0f} MB), tuning {tun['images_per_second']:.1f} img/s "
                  f"for {tun['voxels']} voxels (peak RSS {tun['peak_rss_mb']:.0f} MB)", flush=True)
    for n, (raw1, tun, raw2) in results.items():
        raw = max(raw1["images_per_second"], raw2["images_per_second"])
        ratio = tun["images_per_second"] / raw
        print(summary_line(f"tuning throughput, {n} images", [Check("tuning / raw extraction", ratio, 0.85)],
                           f"{tun['images_per_second']:.1f} vs {raw:.1f} img/s (the faster raw run)"))
    growth = results[large][1]["peak_rss_mb"] / results[small][1]["peak_rss_mb"]
    print(summary_line(f"tuning memory, {large} vs {small} images", [Check("peak RSS ratio", growth, 1.10, False)],
                       f"{results[large][1]['peak_rss_mb']:.0f} vs {results[small][1]['peak_rss_mb']:.0f} MB"))
    print(f"load average {os.getloadavg()[0]:.1f} at end")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
