"""``p2v egomotion pretrain|finetune --data natural``: CaffeNet trunk by egomotion (or slowness) on natural images.

Pretraining writes ``P/<method>/caffenet.pt`` (``egomotion`` or ``sfa_m<margin>``) (a full ``features.caffenet.CaffeNet``
state_dict: conv1-conv5 trained here, fc6-fc8 left at a seeded random
initialisation) with the sidecar ``caffenet.json`` saying so, ``siamese.pt``,
``pretrain.json`` and, for egomotion, ``transformation_accuracy.csv`` (held-out pairs).
Finetuning probes each conv layer with linear classifiers (Table 2.2 analogue).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from encoding.base.atomic import atomic_directory, resumable_directory
from encoding.base.errors import InputError
from features.egomotion.budgets import get_budget, run_precision
from features.egomotion.state_dicts import load_state
from p2v.egomotion.files import say, write_csv, write_json
from p2v.egomotion.settings import FinetuneSettings


def _split_natural(budget, seed: int):
    """Training images and disjoint held-out images (another stimulus collection)."""
    from features.egomotion.natural_data import load_natural_images

    train = load_natural_images(budget.natural_images, budget.image_size, seed)
    heldout = load_natural_images(max(64, budget.natural_images // 5), budget.image_size, seed + 1)
    return train, heldout


def pretrain_natural_command(a) -> None:
    from features.egomotion.natural_pairs import CameraRanges
    from features.egomotion.train import Checkpoints, Loop, method_name, pretrain_natural

    if a.method == "all":
        raise InputError("natural images train one method per run: --method egomotion, or --method sfa --margin M")
    name = method_name(a.method, a.margin)
    if a.protocol != "tuned":
        raise InputError("--protocol seed is the seed's MNIST protocol (Ch. 2.2.4); natural images train with tuned")
    budget = get_budget(a.budget, natural_iterations=a.iterations, natural_batch=a.batch_size, natural_lr=a.lr,
                        crop_size=a.crop_size, natural_images=a.n_images, image_size=a.image_size)
    if budget.crop_size < 67:
        raise InputError(f"--crop-size must be at least 67 for CaffeNet's conv1-pool5, got {budget.crop_size}")
    precision = run_precision(budget, a.device, a.fast, a.compute_dtype)
    train, heldout = _split_natural(budget, a.seed)
    say(f"data: {train.note}; held out: {heldout.note}")
    say(f"budget: {budget.name}: {budget.natural_iterations} iterations x {budget.natural_batch} pairs, "
        f"crops {budget.crop_size}px, device {a.device}")
    say(f"precision: {precision.describe()}")
    ranges = CameraRanges()
    if a.method == "egomotion":
        say(f"top network: {a.top}" + (" (the scaled variant: correlations of the two views' conv2 and conv5 maps; see "
                                       "features.egomotion.correlation)" if a.top == "correlation" else " (the seed's)"))
    say(f"camera motion: pan up to {ranges.shift:g} of the crop, zoom up to {ranges.zoom:g}x, roll up to "
        f"{ranges.rotation:g} degrees, {ranges.bins} bins each; first views with pixel sd < {ranges.min_contrast:g} redrawn")
    settings = {"command": "pretrain", "data": "natural", "method": name, "top": a.top if a.method == "egomotion" else None,
                "ranges": ranges.to_dict(), "data_source": train.source, "budget": budget.to_dict(),
                "precision": precision.to_dict(), "seed": a.seed, "device": str(a.device),
                "heldout_pairs": a.heldout_pairs}
    # one method: the finished files are written below, in the same folder as the checkpoint
    with resumable_directory(a.out, settings, force=a.force) as work:
        checkpoints = Checkpoints(work / f"{name}.checkpoint.pt", a.checkpoint_seconds)
        if checkpoints.path.is_file():
            say(f"{name}: resuming from {checkpoints.path.name}")
        result = pretrain_natural(
            train.images, budget.crop_size, budget.natural_iterations, budget.natural_batch, budget.natural_lr,
            seed=a.seed, device=a.device, precision=precision, ranges=ranges,
            loop=Loop(checkpoints=checkpoints, progress=not a.quiet), method=a.method, margin=a.margin, top=a.top,
        )
        _write_natural_pretraining(a, work, result, budget, train, heldout, ranges, precision)
        checkpoints.path.unlink(missing_ok=True)
    say(f"wrote {a.out}")


def _write_natural_pretraining(a, work, result, budget, train, heldout, ranges, precision) -> None:
    from features.caffenet import CaffeNet
    from features.egomotion.natural_evaluate import transformation_accuracy
    from features.egomotion.table import format_transformation_table
    from features.egomotion.train import seeded

    accuracy = None  # slowness has no top network to ask
    if result.net.top is not None:
        accuracy = transformation_accuracy(result.net, heldout.images, budget.crop_size, a.heldout_pairs, a.seed + 7,
                                           ranges, device=a.device, precision=precision)
        say(format_transformation_table(accuracy, ranges.bins, a.heldout_pairs))
    with seeded(a.seed + 1, "cpu"):
        full = CaffeNet()  # fc6-fc8 keep this seeded random initialisation
    full.features.load_state_dict({k: v.cpu() for k, v in result.net.base.state_dict().items()})
    sidecar = {
        "model": "caffenet",
        "weights": "caffenet.pt",
        "loads_with": "features.caffenet.CaffeNet().load_state_dict(torch.load('caffenet.pt'))",
        "trained": f"features (conv1-conv5): {result.method} pretraining on natural-image pairs (this run)",
        "untrained": "classifier (fc6, fc7, fc8): random initialisation (seed {}), never trained".format(a.seed + 1),
        "trained_layers": ["conv1", "conv2", "conv3", "conv4", "conv5"],
        "untrained_layers": ["fc6", "fc7", "fc8"],
        "train_input": f"{budget.crop_size}x{budget.crop_size} crops, RGB in [0, 1], ImageNet mean/std normalisation",
        "data": train.note,
        "heldout_transformation_accuracy": accuracy,
        "budget": budget.to_dict(),
        "seconds": round(result.seconds, 1),
    }
    # the whole folder, or none of it (force: a run killed after writing it but before finishing resumes here)
    with atomic_directory(work / result.method, force=True) as folder:
        torch.save(full.state_dict(), folder / "caffenet.pt")
        torch.save(result.net.state_dict(), folder / "siamese.pt")
        write_json(folder / "caffenet.json", sidecar)
        summary = result.summary()
        summary.update(data_source=train.source, data_note=train.note, heldout_note=heldout.note,
                       budget=budget.to_dict(), heldout_transformation_accuracy=accuracy, heldout_pairs=a.heldout_pairs,
                       chance=1 / ranges.bins)
        write_json(folder / "pretrain.json", summary)
        if accuracy is not None:
            write_csv(folder / "transformation_accuracy.csv",
                      [{"dimension": k, "accuracy": v, "chance": 1 / ranges.bins, "pairs": a.heldout_pairs}
                       for k, v in accuracy.items()])
    say("caffenet.json: " + json.dumps({k: sidecar[k] for k in ("trained", "untrained", "train_input")}, indent=1))


def finetune_natural_command(settings: FinetuneSettings, found: list[tuple[Path, dict]]) -> None:
    """``finetune`` of natural-image trunks: linear probes of each conv layer (and of the untrained trunk) with
    few labels per category, into ``settings.out`` (``probes.csv``, ``finetune.json``)."""
    from features.caffenet import CaffeNet
    from features.egomotion.natural_data import load_natural_images
    from features.egomotion.natural_evaluate import layer_features, linear_probes
    from features.egomotion.networks import natural_trunk
    from features.egomotion.train import seeded

    folder, info = found[0]  # the stimuli, crops and initialisation seed of the first; others are probed alike
    cfg = info["config"]
    precision = run_precision(get_budget(settings.budget), settings.device, settings.fast, settings.compute_dtype)
    say(f"precision: {precision.describe()}")
    size = int(info["budget"]["image_size"])
    images = load_natural_images(settings.n_images or 600, size, settings.seed + 2)
    say(f"data: {images.note}")
    trunks = []
    for f, i in found:
        trained = CaffeNet()
        trained.load_state_dict(load_state(f / "caffenet.pt"))
        trunks.append((i["method"], trained.features))
    with seeded(int(cfg["seed"]), "cpu"):
        trunks.append(("untrained", natural_trunk()))  # the very initialisation pretraining started from
    rows = []
    for network, trunk in trunks:
        feats = layer_features(trunk, images.images, int(cfg["crop_size"]), device=settings.device,
                               precision=precision, progress=not settings.quiet)
        rows += [r.to_dict() for r in linear_probes(feats, images.labels, network, tuple(settings.per_category),
                                                    settings.runs, settings.seed)]
        say(f"probed {network}")
    with atomic_directory(settings.out, force=settings.force) as tmp:
        write_csv(tmp / "probes.csv", rows)
        write_json(tmp / "finetune.json", {
            "data": "natural", "data_source": images.source, "notes": [images.note],
            "per_category": settings.per_category,
            "runs": settings.runs, "pretrained": [str(f) for f, _ in found],
            "heldout_transformation_accuracy": info.get("heldout_transformation_accuracy"),
            "heldout_pairs": info.get("heldout_pairs"), "chance": info.get("chance"), "pretrain_seconds": info.get("seconds"),
            "precision": precision.to_dict(), "seed": settings.seed,
        })
    say(f"wrote {settings.out}")
