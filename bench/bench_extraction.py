"""Benchmark: the seven AlexNet layers into the feature store vs a plain fp32 forward loop.

Both sides see the same images in the same batches and the same preprocessing
(whole-image antialiased resize to 224, ImageNet normalisation). The plain loop
is torchvision's AlexNet in fp32, run layer by layer by hand, collecting the
seven ReLU outputs as numpy arrays (not kept: holding them would take
2 MB per image). The store side is ``extract_images`` with ``fast=True`` (bf16 +
channels_last where the CPU has native bf16), writing every layer to disk,
including the fast path's agreement check and the final fsync. Each side runs
in its own process so that its peak memory (max RSS) is its own; the sides
alternate ``--repeats`` times and each side's best run counts, because on a
shared machine the load swings more between runs than the sides do. Both use
``--threads`` torch threads (default 1: with 2 cores shared by several jobs, a
second OpenMP thread mostly spins waiting for the first).

Target: store (fast) >= 2.5x the plain loop's images/s, every layer's Pearson r
(fast store vs plain fp32, all activations pooled) >= 0.999.

    python bench/bench_extraction.py                 # --size small: 256 images
    python bench/bench_extraction.py --size paper    # 1386 images (1260 + 126)
    python bench/bench_extraction.py --fp32-store    # also the store's exact path (store overhead)

Weights are random (seed 0): ImageNet weights cannot be downloaded here, and
speed and agreement do not depend on training. Figures are appended to
bench/RESULTS.md under "## Extraction".
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SIZES = {"small": 256, "paper": 1386}
TARGET_RATIO = 2.5
TARGET_R = 0.999


def make_images(n: int, size: int = 256, seed: int = 0) -> np.ndarray:
    """``n`` distinct natural-image crops (skimage.data photos), resized to size x size, uint8."""
    import skimage.data
    import torch

    photos = [
        getattr(skimage.data, name)()
        for name in ("astronaut", "chelsea", "coffee", "rocket", "hubble_deep_field", "immunohistochemistry", "colorwheel")
    ]
    photos = [p[..., :3] for p in photos if p.ndim == 3]
    from bench.common import random_square_crops

    flips = np.random.default_rng(seed + 1)
    out = np.empty((n, size, size, 3), np.uint8)
    for i, square in random_square_crops(photos, n, seed):
        crop = torch.from_numpy(square).permute(2, 0, 1)[None]
        crop = torch.nn.functional.interpolate(crop, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        img = crop[0].permute(1, 2, 0).numpy()
        out[i] = img[:, ::-1] if flips.random() < 0.5 else img
    return out


def phase_store(images_file: Path, out: Path, fast: bool, batch_size: int, threads: int, dtype: str) -> dict:
    import torch

    from features.convnet import load_convnet
    from features.extract import ConvNetSource, extract_images

    torch.set_num_threads(threads)

    images = np.load(images_file, mmap_mode="r")
    source = ConvNetSource(load_convnet("alexnet", weights="random", seed=0), fast=fast)
    start, cpu = time.perf_counter(), time.process_time()
    extract_images(images, source, out, batch_size=batch_size, dtype=dtype, force=True)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"seconds": seconds, "cpu_seconds": cpu, "images_per_s": len(images) / seconds, "peak_rss_gb": _peak_gb()}


def phase_plain(images_file: Path, store_dirs: list[Path], batch_size: int, threads: int) -> dict:
    """Plain fp32 loop; after each batch (untimed) compares it with the stores' rows."""
    import torch
    import torchvision

    from features.store import open_store

    torch.set_num_threads(threads)

    images = np.load(images_file, mmap_mode="r")
    torch.manual_seed(0)
    model = torchvision.models.alexnet().eval()  # same init as load_convnet("alexnet", "random", seed=0)
    taps = {1: "conv1", 4: "conv2", 7: "conv3", 9: "conv4", 11: "conv5"}
    fc_taps = {2: "fc6", 5: "fc7"}
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def forward(batch: np.ndarray) -> dict[str, np.ndarray]:
        x = torch.from_numpy(batch).permute(0, 3, 1, 2)
        x = torch.nn.functional.interpolate(x, size=(224, 224), mode="bilinear", antialias=True, align_corners=False)
        x = (x.contiguous().float() / 255 - mean) / std
        got = {}
        with torch.inference_mode():
            for i, layer in enumerate(model.features):
                x = layer(x)
                if i in taps:
                    got[taps[i]] = x.reshape(len(x), -1).numpy()  # no later op writes into a ReLU output
            x = torch.flatten(model.avgpool(x), 1)
            for i, layer in enumerate(model.classifier):
                x = layer(x)
                if i in fc_taps:
                    got[fc_taps[i]] = x.numpy()
        return got

    stores = [open_store(d) for d in store_dirs]
    stats = [{} for _ in stores]
    max_abs = [0.0 for _ in stores]
    # untimed warm-up (first-call kernel set-up, ~3% of the small run); the store side is timed cold, its
    # agreement check included
    forward(np.ascontiguousarray(images[:2]))
    timed = cpu = 0.0
    for start in range(0, len(images), batch_size):
        t0, c0 = time.perf_counter(), time.process_time()
        got = forward(np.ascontiguousarray(images[start : start + batch_size]))
        timed, cpu = timed + time.perf_counter() - t0, cpu + time.process_time() - c0
        for s, store in enumerate(stores):
            for layer, x in got.items():
                y = np.asarray(store.load(layer)[start : start + len(x)], dtype=np.float32).ravel()
                x = x.ravel()
                acc = stats[s].setdefault(layer, np.zeros(6))
                # sums in float64, products through BLAS: the comparison stays a fraction of the loop
                acc += [x.size, x.sum(dtype=np.float64), y.sum(dtype=np.float64), x @ x, y @ y, x @ y]
                max_abs[s] = max(max_abs[s], float(np.abs(x - y).max()))
    r = []
    for acc_by_layer in stats:
        r.append({})
        for layer, (n, sx, sy, sxx, syy, sxy) in acc_by_layer.items():
            r[-1][layer] = float((sxy - sx * sy / n) / np.sqrt((sxx - sx * sx / n) * (syy - sy * sy / n)))
    return {"seconds": timed, "cpu_seconds": cpu, "images_per_s": len(images) / timed, "peak_rss_gb": _peak_gb(), "r": r, "max_abs": max_abs}


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _run_phase(args: list[str], replaces: Path | None = None) -> dict:
    """Run one phase in a fresh process, after removing the store it ``replaces`` and flushing the page cache.

    Both are untimed preparation: deleting the last run's 2 MB per image, and the
    write-back of its dirty pages, would otherwise land inside the next timed run
    (measured: 1.0 s of unlink in a 10.5 s store run; runs of identical work
    varied from 10.5 to 14.6 s while the previous run's pages were written back).
    """
    if replaces is not None:
        shutil.rmtree(replaces, ignore_errors=True)
    os.sync()
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"phase {args[:2]} failed")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=list(SIZES), default="small")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch threads on both sides (default 1: on a shared machine a second thread mostly waits)",
    )
    parser.add_argument("--dtype", choices=["float32", "float16"], default="float32", help="store dtype")
    parser.add_argument("--repeats", type=int, default=2, help="runs per side, alternating; the best counts")
    parser.add_argument("--work", type=Path, default=ROOT / "bench_out" / "extraction")
    parser.add_argument("--fp32-store", action="store_true", help="also time the store's exact fp32 path")
    parser.add_argument("--keep", action="store_true", help="keep the stores (N x 2 MB per image)")
    parser.add_argument("--no-results", action="store_true", help="do not append to bench/RESULTS.md")
    parser.add_argument("--phase", choices=["store", "plain"], help=argparse.SUPPRESS)
    parser.add_argument("--images", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, nargs="*", help=argparse.SUPPRESS)
    parser.add_argument("--fast", action="store_true", help=argparse.SUPPRESS)
    a = parser.parse_args()

    if a.phase == "store":
        print(json.dumps(phase_store(a.images, a.out[0], a.fast, a.batch_size, a.threads, a.dtype)))
        return 0
    if a.phase == "plain":
        print(json.dumps(phase_plain(a.images, a.out, a.batch_size, a.threads)))
        return 0

    from encoding.base.hardware import fast_path

    n = SIZES[a.size]
    a.work.mkdir(parents=True, exist_ok=True)
    images_file = a.work / f"images_{n}.npy"
    if not images_file.exists():
        np.save(images_file, make_images(n))
    common = ["--images", str(images_file), "--batch-size", str(a.batch_size), "--threads", str(a.threads)]
    fast_dir, exact_dir = a.work / "store_fast", a.work / "store_fp32"
    dirs = [fast_dir] + ([exact_dir] if a.fp32_store else [])
    runs = {"fast": [], "fp32": [], "plain": []}
    # Alternate the sides and keep each one's best run: on a shared machine the load
    # changes between runs more than the sides differ from one run to the next.
    for _ in range(a.repeats):
        runs["fast"].append(_run_phase(["--phase", "store", "--fast", "--dtype", a.dtype, "--out", str(fast_dir), *common],
                                       replaces=fast_dir))
        if a.fp32_store:
            runs["fp32"].append(_run_phase(["--phase", "store", "--dtype", "float32", "--out", str(exact_dir), *common],
                                           replaces=exact_dir))
        runs["plain"].append(_run_phase(["--phase", "plain", "--out", *map(str, dirs), *common]))
    best = {k: max(v, key=lambda run: run["images_per_s"]) if v else None for k, v in runs.items()}
    fast, exact, plain = best["fast"], best["fp32"], best["plain"]
    spread = {
        k: f"{min(r['images_per_s'] for r in v):.1f}-{max(r['images_per_s'] for r in v):.1f}" for k, v in runs.items() if v
    }

    ratio = fast["images_per_s"] / plain["images_per_s"]
    cpu_ratio = plain["cpu_seconds"] / fast["cpu_seconds"]  # not counting time spent waiting for a CPU
    r = plain["r"][0]
    min_r = min(r.values())
    ok = ratio >= TARGET_RATIO and min_r >= TARGET_R
    cpu = platform.processor() or platform.machine()
    where = (
        f"{n} images 256x256 -> 224, {a.dtype} store, batch {a.batch_size}, {a.threads} torch thread(s), best of {a.repeats} "
        f"(img/s ranges: {', '.join(f'{k} {v}' for k, v in spread.items())}), "
        f"{os.cpu_count()} CPUs ({cpu}, load avg {os.getloadavg()[0]:.1f}), fast path {fast_path('cpu').describe()}, random weights"
    )
    r_text = " ".join(f"{k} {v:.6f}" for k, v in r.items())
    lines = [
        f"extraction store fast vs plain fp32 loop ({where}): {fast['images_per_s']:.1f} vs "
        f"{plain['images_per_s']:.1f} img/s, ratio {ratio:.2f}x (target >= {TARGET_RATIO}x; "
        f"CPU-time ratio {cpu_ratio:.2f}x), "
        f"peak RSS {fast['peak_rss_gb']:.2f} vs {plain['peak_rss_gb']:.2f} GB, "
        f"min r {min_r:.6f} (target >= {TARGET_R}) [{r_text}]: {'PASS' if ok else 'FAIL'}"
    ]
    if exact is not None:
        e_ratio = exact["images_per_s"] / plain["images_per_s"]
        exact_ok = plain["max_abs"][1] == 0.0
        lines.append(
            f"extraction store fp32 (float32 store) vs plain fp32 loop: {exact['images_per_s']:.1f} vs {plain['images_per_s']:.1f} img/s, "
            f"ratio {e_ratio:.2f}x (CPU-time ratio {plain['cpu_seconds'] / exact['cpu_seconds']:.2f}x; store overhead, "
            f"no target), peak RSS {exact['peak_rss_gb']:.2f} GB, "
            f"max |store - plain| {plain['max_abs'][1]:.3g} (target 0, exact): {'PASS' if exact_ok else 'FAIL'}"
        )
    for line in lines:
        print(line)
    if not a.no_results:
        stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
        from bench.common import append_results

        append_results("Extraction", [f"- {stamp} `bench/bench_extraction.py --size {a.size}`: {line}" for line in lines])
    if not a.keep:
        for d in dirs:
            shutil.rmtree(d, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
