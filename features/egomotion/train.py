"""Pretraining: egomotion (siamese classification of the transformation) and slowness.

Everything is seeded: the pairs come from a ``torch.Generator`` seeded with
``seed``, the weights and dropout from torch's RNG, forked (so the caller's
random state is untouched) and seeded with the same ``seed``.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from tqdm.auto import tqdm

from encoding.base.atomic import atomic_file
from encoding.base.errors import InputError
from encoding.base.hardware import EXACT, FastPath
from features.egomotion.natural_pairs import CameraRanges, sample_camera_pairs
from features.egomotion.losses import contrastive_loss, egomotion_loss, feature_distance
from features.egomotion.networks import SiameseNet, digit_siamese, natural_siamese, normalize_digits, normalize_rgb
from features.egomotion.digits_pairs import sample_digit_pairs
from features.egomotion.throughput import ThroughputLog

METHODS = ("egomotion", "sfa")


@dataclass
class PretrainResult:
    """A trained BCNN (and TCNN), its training curve and what produced it."""

    method: str  # "egomotion", "sfa_m10", "sfa_m100"
    data: str  # "digits" | "natural"
    net: SiameseNet
    history: list[dict]
    seconds: float
    pairs_seen: int
    config: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {
            "method": self.method,
            "data": self.data,
            "seconds": round(self.seconds, 2),
            "pairs_seen": self.pairs_seen,
            "final": self.history[-1] if self.history else {},
            "config": self.config,
            "history": self.history,
        }


def method_name(method: str, margin: float | None) -> str:
    """``egomotion``, or ``sfa_m<margin>`` as the table names slowness runs."""
    if method == "egomotion":
        return "egomotion"
    if method == "sfa":
        if margin is None or margin <= 0:
            raise InputError("slowness (sfa) training needs a positive --margin")
        return f"sfa_m{margin:g}"
    raise InputError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")


@contextlib.contextmanager
def seeded(seed: int, device: str | torch.device = "cpu") -> Iterator[None]:
    """Fork torch's RNG (CPU, and CUDA when used), seed it, restore it afterwards."""
    device = torch.device(device)
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def autocast(device: str | torch.device, precision: FastPath):
    """Autocast to the fast path's 16-bit dtype, or a no-op for float32."""
    return torch.autocast(device_type=torch.device(device).type, dtype=precision.torch_dtype, enabled=precision.reduced)


def to_memory_format(x: torch.Tensor, precision: FastPath) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last) if precision.channels_last and x.dim() == 4 else x


def to_precision_layout(net: torch.nn.Module, precision: FastPath) -> torch.nn.Module:
    return net.to(memory_format=torch.channels_last) if precision.channels_last else net


def step_lr(optimizer: torch.optim.Optimizer, base_lr: float, iteration: int, iterations: int, warmup: float = 0.05) -> None:
    """Linear warm-up over the first 5%, then constant, divided by 10 for the last quarter.

    The step is the seed's schedule, compressed; the warm-up keeps Adam's first,
    largest steps from silencing ReLUs of a network without normalisation layers.
    """
    ramp = max(1, int(warmup * iterations))
    lr = base_lr * min(1.0, (iteration + 1) / ramp) * (0.1 if iteration >= int(0.75 * iterations) else 1.0)
    for group in optimizer.param_groups:
        group["lr"] = lr


def halving_lr(optimizer: torch.optim.Optimizer, base_lr: float, iteration: int, iterations: int) -> None:
    """The seed's schedule: ``base_lr`` halved after every quarter of the run (every 10K of 40K iterations)."""
    lr = base_lr * 0.5 ** (iteration // max(1, iterations // 4))
    for group in optimizer.param_groups:
        group["lr"] = lr


def _constant_lr(optimizer: torch.optim.Optimizer, base_lr: float, iteration: int, iterations: int) -> None:
    for group in optimizer.param_groups:
        group["lr"] = base_lr


SCHEDULES = {"warmup-step": step_lr, "halving": halving_lr, "constant": _constant_lr}


def make_optimizer(params, lr: float, name: str = "adam") -> torch.optim.Optimizer:
    """``adam``, or ``sgd``: momentum 0.9 and weight decay 5e-4, as the seed's Caffe solvers."""
    if name == "adam":
        return torch.optim.Adam(params, lr=lr)
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=5e-4)
    raise InputError(f"unknown optimizer {name!r} (adam or sgd)")


@dataclass
class Checkpoints:
    """Where a training loop saves its whole state, and how often (wall-clock seconds; 0: every iteration).

    The state is the weights, the optimizer's moments, every random generator
    (torch's, which dropout draws from, and the pair generators), the
    iteration, the curve so far and the metrics of the unfinished log window,
    written atomically. A loop that finds the file continues from it, and ends
    with the weights an uninterrupted run ends with, bit for bit on the CPU in
    float32 (tested); under bf16 autocast too on the same machine, since the
    same kernels see the same inputs. ``on_save(iteration)`` is called after
    each save (tests kill the run there); ``throughput`` logs the pairs/s
    since the previous save (:class:`features.egomotion.throughput.ThroughputLog`).
    """

    path: Path
    every_seconds: float = 120.0
    on_save: Callable[[int], None] | None = None
    throughput: ThroughputLog | None = None


@dataclass(frozen=True)
class Snapshots:
    """Weights written at chosen iterations of one run, so one long run yields its whole scaling curve.

    ``write(iteration, net, history)`` is called right after the optimizer step
    that completes ``iteration`` (the weights an uninterrupted run of that many
    iterations of the *same schedule* has), with the history logged so far. A
    resumed run calls it again only for snapshots after its checkpoint; the
    writer keeps (does not rewrite) a snapshot already on disk.
    """

    iterations: tuple[int, ...]
    write: Callable[[int, torch.nn.Module, list[dict]], None]


@dataclass(frozen=True)
class Loop:
    """How :func:`train_loop` runs, for either pretraining: optimizer, learning-rate schedule, checkpoints, logging.

    ``schedule(optimizer, lr, iteration, iterations)`` sets the learning rate
    (default :func:`step_lr`); ``log_every`` iterations make one row of the
    history (windowed means); ``progress`` shows a bar; ``snapshots`` writes
    the weights at chosen iterations on the way.
    """

    optimizer: str = "adam"
    schedule: Callable | None = None
    checkpoints: Checkpoints | None = None
    log_every: int = 50
    progress: bool = True
    snapshots: Snapshots | None = None

    def to_config(self) -> dict:
        """The ``pretrain.json`` entries: optimizer and schedule names."""
        return {"optimizer": self.optimizer, "schedule": (self.schedule or step_lr).__name__}


def _rng_state(generators, device) -> dict:
    state = {"torch": torch.get_rng_state(), "generators": [g.get_state() for g in generators]}
    if torch.device(device).type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(torch.device(device))
    return state


def _set_rng_state(state: dict, generators, device) -> None:
    torch.set_rng_state(state["torch"])
    for g, s in zip(generators, state["generators"], strict=True):
        g.set_state(s)
    if "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], torch.device(device))


def train_loop(
    net: torch.nn.Module,
    step: Callable[[int], tuple[torch.Tensor, dict]],
    iterations: int,
    lr: float,
    desc: str,
    loop: Loop = Loop(),
    generators: tuple[torch.Generator, ...] = (),
    device: str | torch.device = "cpu",
) -> list[dict]:
    """Minimise ``step(iteration) -> (loss, metrics)``; returns windowed means every ``loop.log_every``.

    ``generators`` are the random generators ``step`` draws from (saved with
    ``loop.checkpoints``).
    """
    schedule, checkpoints, log_every = loop.schedule or step_lr, loop.checkpoints, loop.log_every
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr, loop.optimizer)
    history: list[dict] = []
    window: list[dict] = []
    first, before = 0, 0.0  # iterations and seconds of the run this one continues
    if checkpoints is not None and checkpoints.path.is_file():
        saved = torch.load(checkpoints.path, map_location=device, weights_only=False)
        net.load_state_dict(saved["net"])
        optimizer.load_state_dict(saved["optimizer"])
        _set_rng_state(saved["rng"], generators, device)
        first, history, window, before = saved["iteration"], saved["history"], saved["window"], saved["seconds"]
    start = time.perf_counter() - before
    last_save = time.perf_counter()
    if checkpoints is not None and checkpoints.throughput is not None:
        checkpoints.throughput.start(first)
    bar = tqdm(range(first, iterations), desc=desc, disable=not loop.progress, mininterval=2.0, initial=first,
               total=iterations)
    net.train()
    for it in bar:
        schedule(optimizer, lr, it, iterations)
        loss, metrics = step(it)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{desc}: loss became {loss.item()} at iteration {it}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        window.append({"loss": float(loss.detach()), **metrics})
        if (it + 1) % log_every == 0 or it + 1 == iterations:
            row = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            row = {"iteration": it + 1, "seconds": round(time.perf_counter() - start, 2), **row}
            history.append(row)
            bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k not in ("iteration", "seconds")})
            window = []
        if loop.snapshots is not None and it + 1 in loop.snapshots.iterations:
            loop.snapshots.write(it + 1, net, history)
        if checkpoints is not None and it + 1 < iterations and time.perf_counter() - last_save >= checkpoints.every_seconds:
            state = {"iteration": it + 1, "net": net.state_dict(), "optimizer": optimizer.state_dict(),
                     "rng": _rng_state(generators, device), "history": history, "window": window,
                     "seconds": time.perf_counter() - start}
            with atomic_file(checkpoints.path) as tmp:
                torch.save(state, tmp)
            last_save = time.perf_counter()
            if checkpoints.throughput is not None:
                checkpoints.throughput(it + 1)
            if checkpoints.on_save is not None:
                checkpoints.on_save(it + 1)
    return history


def _accuracies(logits: dict[str, torch.Tensor], labels: dict[str, torch.Tensor]) -> dict[str, float]:
    return {f"acc_{k}": float((v.argmax(1) == labels[k]).float().mean()) for k, v in logits.items()}


def _slowness_step(net: SiameseNet, a: torch.Tensor, b: torch.Tensor, close: torch.Tensor, margin: float
                  ) -> tuple[torch.Tensor, dict]:
    """The contrastive slowness loss of one batch of pairs, and the mean feature distance of close and far pairs."""
    fa, fb = net.pair_features(a, b)
    d = feature_distance(fa, fb).detach()
    metrics = {
        "d_close": float(d[close].mean()) if close.any() else float("nan"),
        "d_far": float(d[~close].mean()) if (~close).any() else float("nan"),
    }
    return contrastive_loss(fa, fb, close, margin), metrics


def pretrain_digits(
    images: np.ndarray,
    method: str = "egomotion",
    margin: float | None = None,
    iterations: int = 1000,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    precision: FastPath = EXACT,
    close_fraction: float = 0.5,
    loop: Loop = Loop(),
) -> PretrainResult:
    """Train the digit BCNN on pairs of ``images`` (uint8 (N, 28, 28), labels unused).

    ``method="egomotion"``: BCNN + TCNN ``F1000-D-Op`` predict (tx, ty, rotation
    bin). ``method="sfa"``: the contrastive slowness loss with ``margin`` on the
    BCNN features; ``close_fraction`` of the pairs are drawn temporally close.
    """
    name = method_name(method, margin)
    if images.ndim != 3 or images.shape[1:] != (28, 28):
        raise InputError(f"digit images must be (N, 28, 28), got {images.shape}")
    pool = torch.from_numpy(np.ascontiguousarray(images)).unsqueeze(1).to(device)  # uint8
    raw = pool.float() / 255.0
    generator = torch.Generator().manual_seed(seed)
    with seeded(seed, device):
        net = digit_siamese(with_top=method == "egomotion").to(device)
        net = to_precision_layout(net, precision)

        def step(_: int) -> tuple[torch.Tensor, dict]:
            pairs = sample_digit_pairs(raw, batch_size, generator, close_fraction if method == "sfa" else None)
            a = to_memory_format(normalize_digits(pairs.a), precision)
            b = to_memory_format(normalize_digits(pairs.b), precision)
            with autocast(device, precision):
                if method == "egomotion":
                    logits = net(a, b)
                    labels = {k: v.to(device) for k, v in pairs.labels.items()}
                    return egomotion_loss(logits, labels), _accuracies(logits, labels)
                return _slowness_step(net, a, b, pairs.close.to(device), margin)

        start = time.perf_counter()
        history = train_loop(net, step, iterations, lr, f"pretrain {name}", loop, (generator,), device)
        seconds = time.perf_counter() - start
    net = net.to(memory_format=torch.contiguous_format).eval()
    config = {
        "method": method, "margin": margin, "iterations": iterations, "batch_size": batch_size, "lr": lr,
        "seed": seed, "device": str(device), "precision": precision.to_dict(), "n_images": int(len(images)),
        "close_fraction": close_fraction if method == "sfa" else None, **loop.to_config(),
    }
    return PretrainResult(name, "digits", net, history, seconds, iterations * batch_size, config)


def pretrain_natural(
    images: np.ndarray,
    crop_size: int = 227,
    iterations: int = 1000,
    batch_size: int = 32,
    lr: float = 1e-4,
    seed: int = 0,
    device: str = "cpu",
    precision: FastPath = EXACT,
    ranges: CameraRanges = CameraRanges(),
    loop: Loop = Loop(),
    method: str = "egomotion",
    margin: float | None = None,
    close_fraction: float = 0.5,
    top: str = "correlation",
) -> PretrainResult:
    """Train CaffeNet conv1-conv5 on camera-motion pairs of ``images``.

    ``images`` is uint8 (N, H, W, 3); crops of ``crop_size`` pixels are taken
    with simulated pan, forward motion (zoom) and roll, 20 classes each.
    ``method="egomotion"``: the TCNN on the two conv5 maps predicts the four
    classes; ``top`` is ``"correlation"`` (the scaled variant that learns on a
    CPU, :mod:`.correlation`) or ``"concat"`` (the seed's ``C256-C128-F500-D-Op``
    on the concatenated maps). ``method="sfa"``: the contrastive slowness loss with ``margin`` on
    the conv5 maps, as the seed's KITTI-SFA-Net: the two views of one camera
    motion are temporally close (the seed: frames at most 7 apart, the same
    pairs egomotion learns from); the other ``1 - close_fraction`` of the
    pairs put a view beside a view of another pair (another photo or place).
    """
    name = method_name(method, margin)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise InputError(f"natural images must be (N, H, W, 3) RGB, got {images.shape}")
    photos = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).contiguous().to(device)
    generator = torch.Generator().manual_seed(seed)
    with seeded(seed, device):
        net = natural_siamese(crop_size, top=top if method == "egomotion" else None).to(device)
        net = to_precision_layout(net, precision)

        def step(_: int) -> tuple[torch.Tensor, dict]:
            pairs = sample_camera_pairs(photos, batch_size, crop_size, generator, ranges)
            a = to_memory_format(normalize_rgb(pairs.a), precision)
            b = to_memory_format(normalize_rgb(pairs.b), precision)
            with autocast(device, precision):
                if method == "egomotion":
                    logits = net(a, b)
                    labels = {k: v.to(device) for k, v in pairs.labels.items()}
                    return egomotion_loss(logits, labels), _accuracies(logits, labels)
                close = torch.arange(batch_size, device=device) < round(close_fraction * batch_size)
                far = (~close).nonzero().flatten()
                b = b.clone()
                b[far] = b[far.roll(1)]  # a view of another pair: another photo, or another place in it
                return _slowness_step(net, a, b, close, margin)

        start = time.perf_counter()
        history = train_loop(net, step, iterations, lr, f"pretrain natural {name}", loop, (generator,), device)
        seconds = time.perf_counter() - start
    net = net.to(memory_format=torch.contiguous_format).eval()
    config = {
        "method": method, "margin": margin, "iterations": iterations, "batch_size": batch_size, "lr": lr, "seed": seed,
        "device": str(device), "precision": precision.to_dict(), "crop_size": crop_size, "n_images": int(len(images)),
        "image_size": list(images.shape[1:3]), "ranges": ranges.to_dict(), "top": top if method == "egomotion" else None,
        "close_fraction": close_fraction if method == "sfa" else None, **loop.to_config(),
    }
    return PretrainResult(name, "natural", net, history, seconds, iterations * batch_size, config)


def _config_dict(obj) -> dict:
    """Dataclass -> dict, for JSON sidecars."""
    return asdict(obj)
