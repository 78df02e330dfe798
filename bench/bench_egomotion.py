"""Egomotion and SFA pretraining throughput: pairs/s, FLOPs per pair, share of the matmul rate.

The SFA (contrastive slowness, m=10) step is timed beside egomotion's at every precision, the two sides
alternating and the best of ``--rounds`` kept (issue 39: SFA should not be slower per pair: its BCNN sees the
same 2 x 125 digits and has no TCNN).

One digit pretraining step is the seed's: both images of 125 pairs through the
BCNN as one batch, the TCNN ``F1000-D-Op`` on the joined features, the three
softmax losses, backward, an optimizer step, and the pairs generated in batch
on the device (affine grids). The natural-image step is the late-fusion
CaffeNet siamese net on crops of the embedded photos. FLOPs are counted by
``torch.utils.flop_counter`` on one forward and backward pass (convolutions and
matmuls; element-wise work and pair generation are not counted, so the share is
a lower bound on the machine's use).

Each precision this machine offers is timed in the same process:
``float32`` (plain NCHW), ``float32 + channels_last``, and ``bfloat16``
autocast (forced where the CPU has no native bf16: emulated, so only a few
steps are timed there). The matmul rate of each dtype is measured in the same
run (``bench.common.matmul_rate``); the share is achieved FLOP/s over it.
The fast path the package picks (``encoding.base.hardware.fast_path``) is marked.

Run: ``python bench/bench_egomotion.py [--iterations 60] [--batch 125]``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import Check, cpu_model, matmul_rate, summary_line  # noqa: E402
from encoding.base.hardware import FastPath, capabilities, fast_path  # noqa: E402
from features.egomotion.natural_pairs import sample_camera_pairs  # noqa: E402
from features.egomotion.losses import egomotion_loss  # noqa: E402
from features.egomotion.digits_data import load_digit_data  # noqa: E402
from features.egomotion.networks import digit_siamese, natural_siamese, normalize_digits, normalize_rgb  # noqa: E402
from features.egomotion.digits_pairs import sample_digit_pairs  # noqa: E402
from features.egomotion.train import Loop, autocast, pretrain_digits, pretrain_natural, to_memory_format  # noqa: E402

TARGET_SHARE = 0.35  # issue 15: the digit step at >= 35% of the matmul rate in the dtype used


def step_flops(net, make_batch, precision: FastPath) -> float:
    """FLOPs of one forward + backward pass (convolutions and matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode

    a, b, labels = make_batch()
    with FlopCounterMode(display=False) as counter:
        with autocast("cpu", precision):
            loss = egomotion_loss(net(to_memory_format(a, precision), to_memory_format(b, precision)), labels)
        loss.backward()
    return float(counter.get_total_flops())


def precisions() -> list[tuple[str, FastPath, bool]]:
    """(label, path, native) for every precision worth timing here."""
    native_bf16 = capabilities("cpu").native_bf16
    return [("float32", FastPath("float32", False, "plain"), True),
            ("float32 + channels_last", FastPath("float32", True, "channels_last"), True),
            ("bfloat16 + channels_last", FastPath("bfloat16", True, "autocast"), native_bf16)]


def timed_pretrain(run, iterations: int) -> float:
    """Seconds per iteration of ``run(iterations)`` after a 3-iteration warm-up."""
    run(3)
    start = time.perf_counter()
    run(iterations)
    return (time.perf_counter() - start) / iterations


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=60, help="timed digit iterations per precision")
    p.add_argument("--batch", type=int, default=125, help="digit pairs per iteration (the seed's 125)")
    p.add_argument("--emulated-iterations", type=int, default=3, help="iterations where bf16 is emulated")
    p.add_argument("--rounds", type=int, default=2, help="timings per side and precision, best kept (default 2)")
    p.add_argument("--natural-iterations", type=int, default=10)
    p.add_argument("--natural-batch", type=int, default=16)
    p.add_argument("--crop", type=int, default=99)
    p.add_argument("--mnist", type=Path, default=None, help="MNIST IDX folder (default: the bundled digits)")
    p.add_argument("--size", default="small", help="accepted for make bench; the sizes are the seed's step")
    a = p.parse_args(argv)

    chosen = fast_path("cpu")
    caps = capabilities("cpu")
    print(f"CPU: {cpu_model()}; torch kernels {caps.kernels}; native bf16 {caps.native_bf16}; "
          f"fast path: {chosen.describe()}")
    rates = {"float32": matmul_rate(2048, torch.float32)}
    rates["bfloat16"] = matmul_rate(2048 if caps.native_bf16 else 256, torch.bfloat16, repeats=1 if not caps.native_bf16 else 3)
    print("matmul rate: " + ", ".join(f"{k} {v / 1e9:.1f} GFLOP/s" for k, v in rates.items()))

    data = load_digit_data(a.mnist)
    images = data.train_images
    raw = torch.from_numpy(np.ascontiguousarray(images[:2000])).unsqueeze(1).float() / 255.0
    gen = torch.Generator().manual_seed(0)

    def digit_batch():
        pairs = sample_digit_pairs(raw, a.batch, gen)
        return normalize_digits(pairs.a), normalize_digits(pairs.b), pairs.labels

    torch.manual_seed(0)
    flops_digit = step_flops(digit_siamese(), digit_batch, FastPath("float32", False, "count"))
    per_pair = flops_digit / a.batch
    print(f"digit step: {per_pair / 1e9:.3f} GFLOP per pair forward + backward ({flops_digit / 1e9:.1f} per step of {a.batch})")

    checks, rows = [], []
    print(f"  (each side best of {a.rounds}, egomotion and SFA m=10 alternating in this process)")
    for label, path, native in precisions():
        n = a.iterations if native else a.emulated_iterations
        best = {"egomotion": 0.0, "sfa": 0.0}
        for _ in range(a.rounds if native else 1):  # alternate the two sides: a shared host drifts within minutes
            for method, margin in (("egomotion", None), ("sfa", 10.0)):
                sec = timed_pretrain(lambda it: pretrain_digits(images, method, margin=margin, iterations=it,
                                                                batch_size=a.batch, precision=path,
                                                                loop=Loop(progress=False)), n)
                best[method] = max(best[method], a.batch / sec)
        pairs_s = best["egomotion"]
        share = per_pair * pairs_s / rates[path.dtype]
        is_fast = (path.dtype, path.channels_last) == (chosen.dtype, chosen.channels_last)
        mark = " <- fast path" if is_fast else ""
        rows.append((is_fast, pairs_s))
        print(f"  digits {label:<26} egomotion {pairs_s:7.1f} pairs/s  {per_pair * pairs_s / 1e9:6.1f} GFLOP/s  "
              f"{100 * share:5.1f}% of the {path.dtype} matmul rate{'' if native else ' (emulated)'}{mark}"
              f"  -> 5M pairs in {5e6 / pairs_s / 3600:.1f} h")
        print(f"  digits {label:<26} SFA m=10  {best['sfa']:7.1f} pairs/s  ({best['sfa'] / pairs_s:.2f}x egomotion's)"
              f"  -> 1M pairs in {1e6 / best['sfa'] / 3600:.1f} h")
        if mark:
            checks.append(Check(f"digit step share of {path.dtype} matmul rate", share, TARGET_SHARE, fmt=".2f"))
            checks.append(Check("SFA m=10 pairs/s over egomotion's (fast path)", best["sfa"] / pairs_s, 1.0,
                                fmt=".2f"))
    fast_rate = next(rate for is_fast, rate in rows if is_fast)
    best = max(rate for _, rate in rows)
    checks.append(Check("fast path pairs/s over the fastest measured", fast_rate / best, 0.95, fmt=".2f"))

    from features.egomotion.natural_data import load_natural_images

    photos = load_natural_images(64, 128, 0).images
    t_photos = torch.from_numpy(np.ascontiguousarray(photos)).permute(0, 3, 1, 2).contiguous()
    ngen = torch.Generator().manual_seed(0)

    def natural_batch():
        pairs = sample_camera_pairs(t_photos, a.natural_batch, a.crop, ngen)
        return normalize_rgb(pairs.a), normalize_rgb(pairs.b), pairs.labels

    torch.manual_seed(0)
    flops_nat = step_flops(natural_siamese(a.crop), natural_batch, FastPath("float32", False, "count"))
    nat_pair = flops_nat / a.natural_batch
    print(f"natural step ({a.crop} px crops): {nat_pair / 1e9:.3f} GFLOP per pair forward + backward")
    for label, path, native in precisions():
        if not native:
            continue
        sec = timed_pretrain(lambda it: pretrain_natural(photos, a.crop, it, a.natural_batch, precision=path,
                                                         loop=Loop(progress=False)), a.natural_iterations)
        pairs_s = a.natural_batch / sec
        print(f"  natural {label:<25} {pairs_s:8.1f} pairs/s  {nat_pair * pairs_s / 1e9:6.1f} GFLOP/s  "
              f"{100 * nat_pair * pairs_s / rates[path.dtype]:5.1f}% of the {path.dtype} matmul rate")
    print(summary_line("egomotion pretraining throughput", checks,
                       f"{cpu_model()}, batch {a.batch}, {a.iterations} iterations per precision"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
