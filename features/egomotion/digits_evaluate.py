"""Digit evaluation (the seed's Table 2.1): finetune BCNN-F500-D-Op on few labels, test error.

Pretrained methods keep their BCNN frozen: its features are computed once per
method and only ``F500-D-Op`` is trained on them. ``scratch`` trains the whole
BCNN-F500-D-Op from random weights on the same labelled digits, for the same
number of iterations (one number per label budget: ``budgets.finetune_iterations``). Each run draws its own labelled subset (class-balanced
and nested: a run's 100 digits are among its 300) and its own initialisation;
all runs test on the whole test set.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from encoding.base.hardware import EXACT, FastPath
from features.egomotion.budgets import FIT_GAIN
from features.egomotion.networks import (
    DIGIT_SIZE,
    FINETUNE_TOP,
    Classifier,
    digit_bcnn,
    finetune_classifier,
    normalize_digits,
)
from features.egomotion.notation import build_network
from features.egomotion.train import (
    SCHEDULES,
    autocast,
    make_optimizer,
    seeded,
    to_memory_format,
    to_precision_layout,
)

N_CLASSES = 10


@dataclass
class FinetuneRun:
    """One finetuning run: a method, a label budget, a run index and its test error."""

    method: str
    n_labels: int
    run: int
    error: float
    n_test: int
    seconds: float
    iterations: int
    train_error: float = float("nan")  # on its own labelled digits: does the finetuning fit them?

    def to_dict(self) -> dict:
        return asdict(self)


def balanced_order(labels: np.ndarray, seed: int) -> np.ndarray:
    """All indices, ordered so that every prefix is as class-balanced as the classes allow.

    Classes are shuffled independently and interleaved round-robin; a class
    that runs out drops from the rotation.
    """
    rng = np.random.default_rng(seed)
    per_class = [rng.permutation(np.flatnonzero(labels == c)) for c in np.unique(labels)]
    order = []
    for i in range(max(len(p) for p in per_class)):
        chunk = [p[i] for p in per_class if i < len(p)]
        order.extend(rng.permutation(chunk))
    return np.asarray(order, dtype=np.int64)


def extract_features(
    base: torch.nn.Module, images: np.ndarray, batch_size: int = 500, device: str = "cpu", precision: FastPath = EXACT,
    progress: bool = False, desc: str = "features",
) -> torch.Tensor:
    """Flattened BCNN features (N, D) float32 on the CPU, for uint8 digits (N, 28, 28)."""
    base = base.to(device).eval()
    out = []
    with torch.no_grad():
        for i in tqdm(range(0, len(images), batch_size), desc=desc, disable=not progress, mininterval=2.0):
            x = normalize_digits(torch.from_numpy(np.ascontiguousarray(images[i : i + batch_size])).to(device))
            with autocast(device, precision):
                f = base(to_memory_format(x, precision))
            out.append(f.float().flatten(1).cpu())
    return torch.cat(out) if out else torch.zeros((0, 0))


@dataclass
class Training:
    """How a classifier is trained: iterations, batch, learning rate, optimizer and schedule (train.SCHEDULES)."""

    iterations: int
    batch_size: int
    lr: float
    optimizer: str = "adam"
    schedule: str = "warmup-step"
    # The stopping rule (issue 39; budgets.FIT_DOUBLINGS): 0 trains exactly ``iterations``; d > 0 trains until the
    # labelled digits are fitted, doubling ``iterations`` at most d times (see :func:`keeps_fitting`)
    doublings: int = 0


@dataclass
class Errors:
    """Test and training error rates; ``at`` holds them after fewer iterations of the same run (``checkpoints``)."""

    test: float
    train: float
    at: dict[int, Errors] = field(default_factory=dict)
    iterations: int | None = None  # how many the run took (the stopping rule decides; else the training's)


def keeps_fitting(previous: float | None, current: float) -> bool:
    """The stopping rule's one decision, on training error alone: train on (double the iterations) while the
    labelled digits are not all fitted and the last doubling lowered the training error by at least
    ``FIT_GAIN`` (a first count, ``previous`` None, goes on unless it fits)."""
    if current == 0:
        return False
    return previous is None or previous - current >= FIT_GAIN


def _train_classifier(model, batch_fn, n: int, training: Training, generator, device, precision, after=None) -> int:
    """Train ``model``; ``after(iterations_done)``, if given, is called after every step, in train mode, and
    stops the run by returning True. Returns the iterations run."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, training.lr, training.optimizer)
    schedule = SCHEDULES[training.schedule]
    model.train()
    bs = min(training.batch_size, n)
    iterations, lr = training.iterations * 2 ** training.doublings, training.lr
    it = -1
    for it in range(iterations):
        schedule(optimizer, lr, it, iterations)
        idx = torch.randint(0, n, (bs,), generator=generator)
        x, y = batch_fn(idx)
        with autocast(device, precision):
            logits = model(x)
        loss = F.cross_entropy(logits.float(), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if after is not None and after(it + 1):
            break
    model.eval()
    return it + 1


def _checkpointed(model, checkpoints, training: Training, errors) -> tuple[dict, Callable[[int], bool] | None]:
    """``(at, after)``: ``after`` fills ``at[i] = errors()`` (in eval mode, no gradient) at each checkpoint ``i``
    below the run's iterations, and applies the stopping rule (``training.doublings``) at ``iterations * 2^k``:
    it returns True where :func:`keeps_fitting` says the labelled digits are fitted. The evaluation draws no random
    number, so under a schedule that ignores the run's length ("constant") ``at[i]`` is what a run of ``i``
    iterations gives, and so is a run the rule stops at ``i``: the rule needs that schedule."""
    if training.doublings and training.schedule != "constant":
        raise ValueError(f"the stopping rule (doublings={training.doublings}) needs the constant finetuning "
                         f"schedule (a stopped run is then a run of that length), got {training.schedule!r}")
    counts = {training.iterations * 2**k for k in range(training.doublings)}
    wanted = {int(c) for c in checkpoints if 0 < int(c) < training.iterations * 2**training.doublings}
    at: dict[int, Errors] = {}
    if not wanted and not counts:
        return at, None
    previous: float | None = None  # the training error at the last count of the rule

    def after(done: int) -> bool:
        nonlocal previous
        if done not in wanted and done not in counts:
            return False
        model.eval()
        e = errors()
        model.train()
        if done in wanted:
            at[done] = e
        if done in counts:
            if not keeps_fitting(previous, e.train):
                return True
            previous = e.train
        return False

    return at, after


def _error(predict, n_test: int, labels: torch.Tensor, batch_size: int = 1000) -> float:
    wrong = 0
    with torch.no_grad():
        for i in range(0, n_test, batch_size):
            wrong += int((predict(i, i + batch_size).argmax(1).cpu() != labels[i : i + batch_size]).sum())
    return wrong / n_test


def finetune_frozen(
    train_features: torch.Tensor, train_labels: np.ndarray, test_features: torch.Tensor, test_labels: np.ndarray,
    training: Training, seed: int, device: str = "cpu", checkpoints: Sequence[int] = (),
) -> Errors:
    """Train ``F500-D-Op`` on frozen BCNN features; return the test and training error rates (and, in ``at``,
    those after each of ``checkpoints`` iterations of the same run)."""
    y = torch.as_tensor(train_labels, dtype=torch.long)
    yt = torch.as_tensor(test_labels, dtype=torch.long)
    generator = torch.Generator().manual_seed(seed)
    with seeded(seed, device):
        top = build_network(FINETUNE_TOP, (train_features.shape[1],), heads={"label": N_CLASSES})
        model = Classifier(torch.nn.Identity(), top).to(device)
        xs, xt = train_features.to(device), test_features.to(device)

        def errors() -> Errors:
            return Errors(_error(lambda i, j: model(xt[i:j]), len(yt), yt), _error(lambda i, j: model(xs[i:j]), len(y), y))

        at, after = _checkpointed(model, checkpoints, training, errors)
        done = _train_classifier(model, lambda idx: (xs[idx.to(device)], y[idx].to(device)), len(y), training,
                                 generator, device, EXACT, after)
        return replace(errors(), at=at, iterations=done)


def train_scratch(
    train_images: np.ndarray, train_labels: np.ndarray, test_images: np.ndarray, test_labels: np.ndarray,
    training: Training, seed: int, device: str = "cpu", precision: FastPath = EXACT, checkpoints: Sequence[int] = (),
) -> Errors:
    """Train the whole BCNN-F500-D-Op from random weights; return the test and training error rates (and, in
    ``at``, those after each of ``checkpoints`` iterations of the same run)."""
    x = normalize_digits(torch.from_numpy(np.ascontiguousarray(train_images))).to(device)
    y = torch.as_tensor(train_labels, dtype=torch.long)
    yt = torch.as_tensor(test_labels, dtype=torch.long)
    generator = torch.Generator().manual_seed(seed)
    with seeded(seed, device):
        model = finetune_classifier(digit_bcnn(), (1, DIGIT_SIZE, DIGIT_SIZE), N_CLASSES).to(device)
        model = to_precision_layout(model, precision)

        def predict(images: np.ndarray, i: int, j: int) -> torch.Tensor:
            xt = normalize_digits(torch.from_numpy(np.ascontiguousarray(images[i:j]))).to(device)
            with autocast(device, precision):
                return model(to_memory_format(xt, precision)).float()

        def errors() -> Errors:
            return Errors(_error(lambda i, j: predict(test_images, i, j), len(yt), yt),
                          _error(lambda i, j: predict(train_images, i, j), len(y), y))

        at, after = _checkpointed(model, checkpoints, training, errors)
        done = _train_classifier(model, lambda idx: (to_memory_format(x[idx.to(device)], precision),
                                                     y[idx].to(device)), len(y), training, generator, device,
                                 precision, after)
        return replace(errors(), at=at, iterations=done)


def finetune_digits(
    bases: dict[str, torch.nn.Module | None],
    train_images: np.ndarray, train_labels: np.ndarray, test_images: np.ndarray, test_labels: np.ndarray,
    trainings: Mapping[int, Training], runs: int = 3,
    seed: int = 0, device: str = "cpu", precision: FastPath = EXACT, progress: bool = True,
    done: Mapping[tuple[str, int, int], FinetuneRun] | None = None, on_run: Callable[[FinetuneRun], None] | None = None,
) -> list[FinetuneRun]:
    """Every method x label budget (the keys of ``trainings``) x run; ``bases[method] = None`` means train from scratch.

    Frozen features are divided by their root mean square over the labelled
    pool, one number per method, so a single learning rate suits methods whose
    feature scales differ by orders of magnitude (the slowness margin sets it).
    Every run is seeded on its own, so a resumed job passes the runs it has in
    ``done`` (by ``(method, n_labels, run)``) and gets the same table;
    ``on_run`` is called after each new run (to record it).
    """
    done = dict(done or {})
    n_labels = list(trainings)
    orders = [balanced_order(train_labels, seed + 1000 * r) for r in range(runs)]
    largest = max(n_labels)
    pool = np.unique(np.concatenate([o[:largest] for o in orders]))
    where = {int(i): k for k, i in enumerate(pool)}
    results: list[FinetuneRun] = []
    total = len(bases) * len(n_labels) * runs
    bar = tqdm(total=total, desc="finetune", disable=not progress)
    for method, base in bases.items():
        if base is not None and any((method, int(n), r) not in done for n in n_labels for r in range(runs)):
            start = time.perf_counter()
            f_pool = extract_features(base, train_images[pool], device=device, precision=precision, progress=progress,
                                      desc=f"features {method}")
            f_test = extract_features(base, test_images, device=device, precision=precision, progress=progress,
                                      desc=f"features {method} (test)")
            rms = float(f_pool.square().mean().sqrt()) or 1.0
            f_pool, f_test = f_pool / rms, f_test / rms
            feature_seconds = (time.perf_counter() - start) / (len(n_labels) * runs)
        for n in n_labels:
            for r in range(runs):
                if (method, int(n), r) in done:
                    results.append(done[(method, int(n), r)])
                    bar.update(1)
                    continue
                idx = orders[r][:n]
                run_seed = seed + 1000 * r + n
                start = time.perf_counter()
                if base is None:
                    err = train_scratch(train_images[idx], train_labels[idx], test_images, test_labels, trainings[n],
                                        run_seed, device, precision)
                    extra = 0.0
                else:
                    rows = torch.as_tensor([where[int(i)] for i in idx])
                    err = finetune_frozen(f_pool[rows], train_labels[idx], f_test, test_labels, trainings[n],
                                          run_seed, device)
                    extra = feature_seconds
                result = FinetuneRun(method, int(n), r, float(err.test), len(test_labels),
                                     time.perf_counter() - start + extra, err.iterations, float(err.train))
                results.append(result)
                if on_run is not None:
                    on_run(result)
                bar.set_postfix(method=method, n=n, error=f"{err.test:.3f}")
                bar.update(1)
    bar.close()
    return results
