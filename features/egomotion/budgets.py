"""Compute budgets: ``quick`` (minutes on two CPU cores) and ``paper`` (the seed's scale).

The seed trains its digit networks for 40K iterations on 5M pairs (batch 125).
``quick`` keeps every architecture and protocol and shrinks only the number
of pairs seen, so its numbers are a lower bound on what the method does.

``quick`` was sized on real MNIST on 2 cores (bf16 autocast), whole chain
(three pretrainings, then 4 methods x 4 label budgets x 3 runs) timed in one
run on an otherwise idle machine: 1100 iterations of 64 pairs, egomotion
356 s, SFA 199 s and 189 s, finetuning 617 s, 23 minutes in all
(docs/egomotion_quick_mnist). An earlier run at 1500 iterations gave the same
errors within the run-to-run spread (13.9 / 7.2% vs 14.0 / 7.5% at 100 / 300
labels for egomotion). Measured there (frozen BCNN, 3 runs, 100 / 300
labels): Adam at 3e-4 kept 81% of conv2's channels alive where 1e-3 kept
29%; 700, 1500 and 3000 iterations, and SGD with momentum, all gave
13.9-14.7% / 7.0-7.9% error. At 11,000 iterations (46 min of pretraining
alone, over the chain's 30 minutes) every label budget improved, to
13.2 / 6.1% (docs/egomotion_mnist_11000).

Under the seed's protocol (563 iterations x 125 pairs; finetuning iterations
growing with the labelled set, ``finetune_iterations``) the whole chain took
40.3 minutes on 2 AVX2 cores in float32 (docs/egomotion_seed_quick_mnist).

Natural images, ``quick``: 6,000 iterations of 16 pairs (99-pixel crops of
1,000 stimuli at 512 pixels), Adam at 3e-4, with the correlation top: 40.5
minutes on 2 AVX2 cores in float32, and every transformation dimension at
3-9x chance on held-out pairs (docs/egomotion_quick_natural).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

from encoding.base.errors import InputError
from encoding.base.hardware import FastPath, fast_path, resolve_device


@dataclass(frozen=True)
class Budget:
    """Iterations, batch sizes and learning rates of one run (Adam throughout)."""

    name: str
    # Digit pretraining (egomotion and slowness alike).
    iterations: int
    batch_size: int
    lr: float
    # Finetuning BCNN-F500-D-Op on labelled digits (scratch trains the BCNN too):
    # finetune_iterations fit up to finetune_fits labelled digits; a larger set of n
    # gets (n / finetune_fits) ** FIT_EXPONENT times as many (finetune_iterations(), below).
    finetune_iterations: int
    finetune_batch: int
    finetune_lr: float
    finetune_fits: int
    # Natural-image egomotion pretraining.
    natural_iterations: int
    natural_batch: int
    natural_lr: float
    crop_size: int
    natural_images: int
    image_size: int
    # The fast path where the device has one (encoding.base.hardware.fast_path: bf16 autocast
    # only where it is native); the numerics change, and the choice is recorded.
    fast: bool = True

    @property
    def pairs(self) -> int:
        return self.iterations * self.batch_size

    def to_dict(self) -> dict:
        return asdict(self)


# How the finetuning iterations that let BCNN-F500-D-Op, trained from scratch, fit its
# labelled digits grow with their number (measured: finetune_iterations).
FIT_EXPONENT = 0.6
#: The stopping rule of issue 39 (``p2v egomotion finetune --until-fit``): from the rule's count, double the
#: finetuning iterations while a doubling lowers the training error on the labelled digits by at least FIT_GAIN
#: (0.1 points) and they are not all fitted, at most FIT_DOUBLINGS times (64x). One rule for every method, on training
#: error only: measured (docs/egomotion_paper_mnist/head_fit/summary.md), SFA's heads need 2x / 4x / 8x / > 32x the
#: count at 100 / 300 / 1K / 10K labels, egomotion's and scratch's 1-2x, so a fixed count fair to SFA would give
#: scratch 32x what it needs.
FIT_GAIN = 0.001
FIT_DOUBLINGS = 6

BUDGETS = {
    "quick": Budget(
        name="quick",
        iterations=1100,
        batch_size=64,
        lr=3e-4,
        finetune_iterations=250,
        finetune_batch=50,
        finetune_lr=1e-3,
        finetune_fits=300,
        natural_iterations=6000,
        natural_batch=16,
        natural_lr=3e-4,
        crop_size=99,
        natural_images=1000,
        image_size=512,
    ),
    "paper": Budget(
        name="paper",
        iterations=40_000,
        batch_size=125,
        lr=3e-4,
        finetune_iterations=4000,
        finetune_batch=125,
        finetune_lr=1e-3,
        finetune_fits=10_000,  # the seed's 4K x 125 examples: "50 epochs for the 10K labelled examples"
        natural_iterations=40_000,
        natural_batch=125,
        natural_lr=1e-4,
        crop_size=227,
        natural_images=20_000,
        image_size=384,
    ),
}


@dataclass(frozen=True)
class Protocol:
    """How the networks are trained: optimizer, learning rates, batches and schedules.

    ``None`` fields take the budget's value. ``tuned`` is this package's
    (Adam, tuned on MNIST); ``seed`` is the seed's Caffe protocol (Ch. 2.2.4):
    40K iterations of 125 pairs at an initial learning rate of 0.01, halved
    every 10K iterations (every quarter of a shorter budget: the same shape),
    finetuning for 4K iterations at a constant 0.01 (batch 125: "50 epochs for
    the 10K labelled examples"). The seed does not name its solver's momentum
    and weight decay; Caffe's usual 0.9 and 5e-4 are assumed.
    """

    name: str
    optimizer: str  # "adam" | "sgd" (train.make_optimizer)
    schedule: str  # pretraining: "warmup-step" (train.step_lr) | "halving" (train.halving_lr)
    finetune_schedule: str  # "warmup-step" | "constant"
    lr: float | None = None
    batch_size: int | None = None
    finetune_lr: float | None = None
    finetune_batch: int | None = None
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


PROTOCOLS = {
    "tuned": Protocol("tuned", "adam", "warmup-step", "warmup-step",
                      note="Adam at the budget's learning rates; 5% linear warm-up, then constant, /10 for the last "
                           "quarter (tuned on MNIST: docs/egomotion_quick_mnist)"),
    "seed": Protocol("seed", "sgd", "halving", "constant", lr=0.01, batch_size=125, finetune_lr=0.01,
                     finetune_batch=125,
                     note="the seed's: SGD, lr 0.01 halved every quarter of the iterations (10K of 40K), batch 125; "
                          "finetuning at a constant 0.01, batch 125; momentum 0.9 and weight decay 5e-4 assumed "
                          "(Caffe's usual solver; the seed does not say)"),
}


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise InputError(f"unknown protocol {name!r} (choose from {', '.join(PROTOCOLS)})")
    return PROTOCOLS[name]


def _apply_protocol(budget: Budget, protocol: Protocol) -> Budget:
    """The budget with the protocol's learning rates and batch sizes (digit pretraining and finetuning).

    A budget is a number of pairs (and of labelled examples): a protocol with
    another batch size runs as many iterations as keep it (paper: 40K x 125 =
    5M pairs, 4K x 125 finetuning examples, as the seed; quick: 563 x 125 pairs).
    """
    changes = {k: v for k, v in (("lr", protocol.lr), ("finetune_lr", protocol.finetune_lr)) if v is not None}
    if protocol.batch_size is not None:
        changes.update(batch_size=protocol.batch_size, iterations=max(1, round(budget.pairs / protocol.batch_size)))
    if protocol.finetune_batch is not None:
        examples = budget.finetune_iterations * budget.finetune_batch
        changes.update(finetune_batch=protocol.finetune_batch,
                       finetune_iterations=max(1, round(examples / protocol.finetune_batch)))
    return replace(budget, **changes)


def get_budget(name: str, protocol: Protocol | None = None, **overrides) -> Budget:
    """A named budget under ``protocol`` (its rates and batches), with some fields replaced (``None`` ignored)."""
    if name not in BUDGETS:
        raise InputError(f"unknown budget {name!r} (choose from {', '.join(BUDGETS)})")
    changes = {k: v for k, v in overrides.items() if v is not None}
    bad = [k for k, v in changes.items() if isinstance(v, (int, float)) and not isinstance(v, bool) and v <= 0]
    if bad:
        raise InputError(f"budget values must be positive: {', '.join(bad)}")
    base = BUDGETS[name] if protocol is None else _apply_protocol(BUDGETS[name], protocol)
    return replace(base, **changes)


def finetune_iterations(budget: Budget, n_labels: int) -> int:
    """Finetuning iterations for ``n_labels`` labelled digits: the budget's, more where scratch needs them to fit.

    Every method gets the same iterations for a label budget, so that none wins
    by another being cut short. The quick budget's 12,500 examples (100 x 125
    under the seed's protocol) fit 100 and 300 labels (training error 0.0%) but
    not 1,000 or 10,000. Measured on real MNIST under the seed's protocol, one
    run each (``bench/egomotion_fit.py``; the scratch network's error on its own
    labelled digits, AMD EPYC, float32):

    - 1,000 labels: 2.1% after 100 iterations, 0.1% after 200, 0.0% after 300;
    - 10,000 labels: 5.2% after 100, 1.2% after 400, 0.50% after 800 (0.45% in
      another run, with its own labelled digits and seed).

    The iterations for a fit (training error <= 0.5%) grow as about the 0.6th
    power of the labelled set: 300 -> 1,000 -> 10,000 labels, 100 -> 206 -> 820
    iterations. In the quick chain that followed (3 runs per label budget),
    scratch's training error was 0.0 / 0.0 / 0.1 / 0.4% at 100 / 300 / 1,000 /
    10,000 labels (docs/egomotion_seed_quick_mnist). Under another protocol's
    batch the examples seen stay the same. The paper budget's 4K iterations fit its 10,000 labels: the seed's
    protocol is untouched there.
    """
    grow = max(1.0, n_labels / budget.finetune_fits) ** FIT_EXPONENT
    return math.ceil(budget.finetune_iterations * grow - 1e-9)


def run_precision(budget: Budget, device: str, fast: bool | None = None, dtype: str | None = None) -> FastPath:
    """The dtype and layout a run computes in: the budget's ``fast`` unless overridden, or a forced ``dtype``.

    Checks ``device`` first, so that a missing GPU is one line before any work.
    """
    resolve_device(device)
    return fast_path(device, budget.fast if fast is None else fast, dtype)
