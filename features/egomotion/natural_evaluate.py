"""Natural-image evaluations: transformation accuracy (Table 2.4 analogue) and
per-layer linear classifiers with few labels per category (Table 2.2 analogue).

The seed compares egomotion features with ImageNet-trained ones on SUN scenes;
here the comparison is with the same CaffeNet trunk before training (its seeded
random initialisation), on the embedded stimuli's categories. The stimuli are
multi-label, so each category gets a one-vs-rest linear classifier trained on
k positive and k negative images; its balanced accuracy on all other images
(chance 0.5) is averaged over categories. The classifier is ridge-regularised
least squares on standardised features, in closed form (10-40 training images
in hundreds of dimensions: an iterative logistic regression costs ~100x more
here and is separable anyway).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from encoding.base.hardware import EXACT, FastPath
from features.egomotion.natural_pairs import CameraRanges, sample_camera_pairs
from features.egomotion.networks import SiameseNet, normalize_rgb
from features.egomotion.train import autocast, to_memory_format

TRUNK_LAYERS = ("conv1", "conv2", "conv3", "conv4", "conv5")


@dataclass
class ProbeRun:
    """Mean one-vs-rest balanced accuracy of one layer's linear classifiers."""

    network: str
    layer: str
    per_category: int
    run: int
    accuracy: float
    n_categories: int

    def to_dict(self) -> dict:
        return asdict(self)


def transformation_accuracy(
    net: SiameseNet, images: np.ndarray, crop_size: int, n_pairs: int = 512, seed: int = 0,
    ranges: CameraRanges = CameraRanges(), batch_size: int = 64, device: str = "cpu", precision: FastPath = EXACT,
) -> dict[str, float]:
    """Per-head accuracy of the egomotion network on fresh pairs of (held-out) ``images``."""
    photos = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).contiguous().to(device)
    generator = torch.Generator().manual_seed(seed)
    net = net.to(device).eval()
    correct: dict[str, int] = {}
    done = 0
    with torch.no_grad():
        while done < n_pairs:
            n = min(batch_size, n_pairs - done)
            pairs = sample_camera_pairs(photos, n, crop_size, generator, ranges)
            with autocast(device, precision):
                logits = net(to_memory_format(normalize_rgb(pairs.a), precision), to_memory_format(normalize_rgb(pairs.b), precision))
            for k, v in logits.items():
                correct[k] = correct.get(k, 0) + int((v.argmax(1).cpu() == pairs.labels[k]).sum())
            done += n
    return {k: c / n_pairs for k, c in correct.items()}


def layer_features(
    trunk: torch.nn.Sequential, images: np.ndarray, input_size: int, pooled: int = 2,
    batch_size: int = 32, device: str = "cpu", precision: FastPath = EXACT, progress: bool = False,
) -> dict[str, np.ndarray]:
    """ReLU outputs of conv1-conv5, average-pooled to ``pooled`` x ``pooled``, flattened.

    Images (uint8 (N, H, W, 3)) are resized (not cropped) to ``input_size``.
    """
    trunk = trunk.to(device).eval()
    out: dict[str, list[np.ndarray]] = {name: [] for name in TRUNK_LAYERS}
    with torch.no_grad():
        for i in tqdm(range(0, len(images), batch_size), desc="layer features", disable=not progress, mininterval=2.0):
            x = torch.from_numpy(np.ascontiguousarray(images[i : i + batch_size])).to(device)
            x = x.permute(0, 3, 1, 2).float() / 255.0
            x = F.interpolate(x, size=(input_size, input_size), mode="bilinear", align_corners=False, antialias=True)
            x = to_memory_format(normalize_rgb(x), precision)
            with autocast(device, precision):
                for name, module in trunk.named_children():
                    x = module(x)
                    if name.startswith("relu"):
                        layer = "conv" + name[len("relu"):]
                        out[layer].append(F.adaptive_avg_pool2d(x.float(), pooled).flatten(1).cpu().numpy())
    return {k: np.concatenate(v) for k, v in out.items() if v}


def ridge_classifier(x_train: np.ndarray, y_train: np.ndarray, alpha: float = 1.0):
    """Binary ridge classifier (targets -1/+1, intercept), as scikit-learn's ``RidgeClassifier``.

    Solved in the dual, ``w = Xc^T (Xc Xc^T + alpha I)^-1 yc``, which is cheap
    for few training images in many dimensions. Returns ``predict(x) -> bool``.
    """
    x_train = np.asarray(x_train, dtype=np.float64)
    t = np.where(np.asarray(y_train, dtype=bool), 1.0, -1.0)
    mean, t_mean = x_train.mean(0), t.mean()
    xc = x_train - mean
    w = xc.T @ np.linalg.solve(xc @ xc.T + alpha * np.eye(len(t)), t - t_mean)
    b = t_mean - mean @ w
    return lambda x: (np.asarray(x, dtype=np.float64) @ w + b) > 0


def balanced_accuracy(truth: np.ndarray, predicted: np.ndarray) -> float:
    """Mean of the recall of positives and of negatives."""
    truth, predicted = np.asarray(truth, dtype=bool), np.asarray(predicted, dtype=bool)
    return float(np.mean([np.mean(predicted[truth == v] == v) for v in (True, False) if (truth == v).any()]))


def linear_probes(
    features: dict[str, np.ndarray], labels: np.ndarray, network: str, per_category: tuple[int, ...] = (5, 20),
    runs: int = 3, seed: int = 0, alpha: float = 1.0,
) -> list[ProbeRun]:
    """One-vs-rest linear classifier per category with k positives and k negatives per run.

    Features are standardised with the training images' mean and sd.
    Categories with fewer than k + 1 positives or negatives are skipped (the
    +1 leaves at least one of each to test on).
    """
    labels = np.asarray(labels).astype(bool)
    results: list[ProbeRun] = []
    for k in per_category:
        usable = [c for c in range(labels.shape[1]) if k < labels[:, c].sum() < len(labels) - k]
        for run in range(runs):
            rng = np.random.default_rng(seed + 1000 * run + k)
            picks = {}
            for c in usable:
                pos, neg = np.flatnonzero(labels[:, c]), np.flatnonzero(~labels[:, c])
                picks[c] = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
            for layer, x in features.items():
                scores = []
                for c, train in picks.items():
                    test = np.setdiff1d(np.arange(len(labels)), train)
                    mu, sd = x[train].mean(0), x[train].std(0)
                    sd[sd == 0] = 1.0
                    predict = ridge_classifier((x[train] - mu) / sd, labels[train, c], alpha)
                    scores.append(balanced_accuracy(labels[test, c], predict((x[test] - mu) / sd)))
                results.append(ProbeRun(network, layer, k, run, float(np.mean(scores)) if scores else float("nan"), len(scores)))
    return results
