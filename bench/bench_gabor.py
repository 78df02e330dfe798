"""Benchmark: features.gabor.GaborPyramid against pymoten's static Gabor pyramid.

Both sides start from the same uint8 RGB images and compute the same channels:
pymoten converts them with ``moten.io.imagearray2luminance`` (PIL Lanczos
resize, CIE L*) and projects them with ``project_stimulus`` (its reference
per-filter loop) or ``project_stimulus_batched`` (its batched bank matmul),
in float64 numpy. Ours is ``GaborPyramid(...)(images)`` including building
the filter bank, in float32 (and bfloat16) torch. Pyramids:

* ``small``   -- pymoten's ``StimulusStaticGaborPyramid`` defaults, 300 channels at 64 x 64.
* ``kay2008`` -- 10,921 channels at 128 x 128, handed to pymoten as its filter dicts.

Target: ours >= 3x pymoten's images/s (each of its paths), with every
channel's Pearson r across images (ours vs pymoten) >= 0.99. Two timings:
end to end (uint8 images -> features, building the bank included) and
projection only (the same pymoten luminance -> features), each the best of
a few calls. Both sides resize with PIL, which bounds the end-to-end ratio
for small, cheap pyramids.

    python bench/bench_gabor.py                 # --size small: 256 (small) / 48 (kay2008) images, ~2 min
    python bench/bench_gabor.py --size paper    # 1386 images (1260 + 126): ~10 min

Images are crops of skimage.data photos. Both sides run with ``--threads``
threads (default 1). Figures are appended to bench/RESULTS.md under "## Gabor".
"""
from __future__ import annotations

import argparse
import datetime
import os
import sys
from pathlib import Path


def _threads_from_argv(default: str = "1") -> str:
    for k, arg in enumerate(sys.argv):
        if arg == "--threads" and k + 1 < len(sys.argv):
            return sys.argv[k + 1]
        if arg.startswith("--threads="):
            return arg.split("=", 1)[1]
    return default


# Both sides get the same thread count, set before numpy and torch load their BLAS/OpenMP pools.
THREADS = _threads_from_argv()
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = THREADS

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import append_results, cpu_model, measure, mib, random_square_crops  # noqa: E402

TARGET_RATIO = 3.0
TARGET_R = 0.99
# size -> (input side in pixels, [(pyramid, number of images, pymoten paths to time)]).
# pymoten builds its kay2008 bank (10,921 x 16,384 pixels) in a minute or more whatever the
# number of images, so --size small times only its per-filter loop there, on fewer images.
SIZES = {
    "small": (160, [("small", 256, ("per-filter", "batched")), ("kay2008", 48, ("per-filter",))]),
    "paper": (256, [("small", 1386, ("per-filter", "batched")), ("kay2008", 1386, ("per-filter", "batched"))]),
}


def make_images(n: int, size: int, seed: int = 0) -> np.ndarray:
    """``n`` crops of skimage's photos at random scales, resized (PIL bicubic) to ``size``, uint8 RGB."""
    import skimage.data
    from PIL import Image

    photos = [skimage.data.astronaut(), skimage.data.chelsea(), skimage.data.coffee(), skimage.data.rocket(),
              skimage.data.hubble_deep_field(), skimage.data.immunohistochemistry(),
              np.stack([skimage.data.camera()] * 3, axis=-1)]
    out = np.empty((n, size, size, 3), np.uint8)
    for i, crop in random_square_crops(photos, n, seed):
        out[i] = np.asarray(Image.fromarray(crop).resize((size, size), Image.BICUBIC))
    return out


def pymoten_filters(pyramid) -> list[dict]:
    """Our channel table as pymoten's static filter dicts (temporal frequency 0, one frame)."""
    c = pyramid.channels
    h, w = pyramid.image_size
    return [dict(centerh=c.centerh[i], centerv=c.centerv[i], direction=c.orientation[i],
                 spatial_freq=c.spatial_freq[i], spatial_env=c.spatial_env[i], temporal_freq=0.0,
                 temporal_env=np.inf, filter_temporal_width=1, aspect_ratio=w / h, stimulus_fps=1,
                 spatial_phase_offset=0.0) for i in range(len(c))]


def pymoten_luminance(images: np.ndarray, size: tuple) -> np.ndarray:
    import moten

    return moten.io.imagearray2luminance(images, size=size)


def pymoten_project(lum: np.ndarray, filters: list[dict], nonlinearity: str, path: str) -> np.ndarray:
    import moten
    import moten.core

    moten.core.iterator_func = lambda items, *args, **kwargs: items  # no per-filter progress bar
    out_nl = {"log1p": np.log1p, "log": moten.utils.log_compress}[nonlinearity]
    project = moten.core.project_stimulus if path == "per-filter" else moten.core.project_stimulus_batched
    return project(lum, filters, output_nonlinearity=out_nl, vhsize=lum.shape[1:], dtype="float64")


def our_pyramid(name: str, dtype):
    from features.gabor import GaborPyramid

    if name == "small":  # exactly pymoten's StimulusStaticGaborPyramid, with its log(E + 1e-5)
        return GaborPyramid.from_pymoten(image_size=(64, 64), dtype=dtype)
    return GaborPyramid.from_preset(name, dtype=dtype)


def run_ours(images: np.ndarray, name: str, dtype) -> np.ndarray:
    """End to end: build the bank, uint8 images -> features."""
    return our_pyramid(name, dtype)(images, progress=False).numpy()


def project_ours(lum, name: str, dtype) -> np.ndarray:
    """Projection only: build the bank, luminance -> features."""
    from features.gabor import apply_nonlinearity

    pyramid = our_pyramid(name, dtype)
    return apply_nonlinearity(pyramid.energies(lum), pyramid.params.nonlinearity).numpy()


def best_of(fn, *args):
    """The fastest of a few calls (5 under a second, 3 under 30 s, else 1), the same rule for both sides:
    on this shared machine other jobs only ever slow a call down."""
    best = measure(fn, *args)
    repeats = 5 if best.seconds < 1 else 3 if best.seconds < 30 else 1
    for _ in range(repeats - 1):
        again = measure(fn, *args)
        best = again if again.seconds < best.seconds else best
    return best


def columnwise_r(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a - a.mean(0), b - b.mean(0)
    return (a * b).sum(0) / np.sqrt((a * a).sum(0) * (b * b).sum(0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=list(SIZES), default="small")
    parser.add_argument("--no-results", action="store_true", help="do not append to bench/RESULTS.md")
    parser.add_argument("--threads", default="1", help="threads for both sides (default 1: this machine's "
                        "2 cores are shared, and oversubscribed OpenMP pools make timings erratic)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(int(THREADS))

    side, plan = SIZES[args.size]
    all_images = make_images(max(n for _, n, _ in plan), side)
    stamp = datetime.datetime.now().isoformat(timespec="minutes")
    lines = [f"### {stamp}  --size {args.size}: natural-photo crops of {side} x {side}, {cpu_model()}, "
             f"load average at start {os.getloadavg()[0]:.1f} (shared machine)", "",
             "| pyramid | channels | images | method | end-to-end images/s | projection images/s | peak RSS "
             "| min r | median r |", "|---|---|---|---|---|---|---|---|---|"]
    summary, passed_e2e, passed_proj = [], True, True
    for name, n, paths in plan:
        images = all_images[:n]
        reference = our_pyramid(name, torch.float32)
        filters, nonlinearity, size = pymoten_filters(reference), reference.params.nonlinearity, reference.image_size
        print(f"{name}: {reference.n_channels} channels at {size}, {n} images", flush=True)
        lum = pymoten_luminance(images, size)  # the same luminance for both projection timings
        lum32 = torch.as_tensor(lum, dtype=torch.float32)
        seconds, projection, outputs = {}, {}, {}
        for label, dtype in (("ours fp32", torch.float32), ("ours bf16", torch.bfloat16)):
            run_ours(images[:2], name, dtype)  # warm-up: thread pools, first-call kernels
            e2e = best_of(run_ours, images, name, dtype)
            seconds[label], outputs[label] = e2e.seconds, (e2e.result, e2e.peak_bytes)
            projection[label] = best_of(project_ours, lum32, name, dtype).seconds
        m_lum = best_of(pymoten_luminance, images, size)
        for path in paths:
            label = f"pymoten {path}"
            m = best_of(pymoten_project, m_lum.result, filters, nonlinearity, path)
            seconds[label], projection[label] = m_lum.seconds + m.seconds, m.seconds
            outputs[label] = (m.result, max(m.peak_bytes, m_lum.peak_bytes))
        truth = outputs[f"pymoten {paths[0]}"][0]
        r_min = {}
        for label, (result, peak) in outputs.items():
            r = columnwise_r(result.astype(np.float64), truth)
            r_min[label] = r.min()
            lines.append(f"| {name} | {reference.n_channels} | {n} | {label} | {n / seconds[label]:.1f} "
                         f"| {n / projection[label]:.1f} | {mib(peak)} | {r.min():.5f} | {np.median(r):.6f} |")
            print(f"  {label:20s} end-to-end {n / seconds[label]:8.1f} img/s, projection {n / projection[label]:8.1f} "
                  f"img/s, r min {r.min():.5f} median {np.median(r):.6f}", flush=True)
        for ours in ("ours fp32", "ours bf16"):
            for path in paths:
                theirs = f"pymoten {path}"
                for stage, times in (("end-to-end", seconds), ("projection", projection)):
                    ratio = times[theirs] / times[ours]
                    passed = ratio >= TARGET_RATIO and r_min[ours] >= TARGET_R
                    if ours == "ours fp32":  # bf16 is an option, not the default
                        if stage == "end-to-end":
                            passed_e2e &= passed
                        else:
                            passed_proj &= passed
                    summary.append(f"gabor {name} {ours} vs {theirs}, {stage}: {ratio:.3g}x (target >= "
                                   f"{TARGET_RATIO:g}), min r {r_min[ours]:.4f} (target >= {TARGET_R:g}) "
                                   f"{'PASS' if passed else 'FAIL'}")
    overall = [f"gabor overall, fp32 (the default), end-to-end: {'PASS' if passed_e2e else 'FAIL'}",
               f"gabor overall, fp32 (the default), projection: {'PASS' if passed_proj else 'FAIL'}"]
    lines += ["", *summary, *overall, f"(load average at end {os.getloadavg()[0]:.1f})"]
    print("\n".join(summary + overall))
    if not args.no_results:
        append_results("Gabor", lines)
        print("appended to bench/RESULTS.md")
    return 0 if passed_e2e and passed_proj else 1


if __name__ == "__main__":
    raise SystemExit(main())
