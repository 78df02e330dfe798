"""Feature sources rebuilt from a store's manifest (model, weights, layers, preprocessing).

Voxel tuning streams new images through the very extractor that made a
fit's feature store; :func:`rebuild_source` makes it again and
:func:`check_reproduces` proves it by recomputing the store's first rows.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from encoding.base.errors import InputError


@dataclass
class StreamSource:
    """Computes some spaces of one store for batches of collection images."""

    store_path: Path
    model: str
    spaces: list[str]
    n_features: dict[str, int]
    source: object | None  # features.extract.FeatureSource, None for categories
    round_float16: bool
    description: str
    label_columns: np.ndarray | None = None  # categories: collection label column per feature

    def features(self, images: np.ndarray, labels: np.ndarray | None, device: str) -> dict[str, torch.Tensor]:
        if self.source is None:
            if labels is None:
                raise InputError("the categories space needs category labels: only the embedded collection has them")
            return {self.spaces[0]: torch.as_tensor(labels[:, self.label_columns].astype(np.float32), device=device)}
        out = {s: torch.empty((len(images), self.n_features[s]), dtype=torch.float32, device=device) for s in self.spaces}
        self.source.compute(images, out)
        if self.round_float16:  # as the store's float16 rows were rounded
            out = {s: v.half().float() for s, v in out.items()}
        return out


def rebuild_source(store, spaces: list[str], device: str, image_size: int, label_names) -> StreamSource:
    """The extractor that made ``store``, for ``spaces`` only; InputError when it cannot be rebuilt."""
    from features.extract import ConvNetSource, make_source
    from features.store import describe_weights, normalise

    m = store.manifest
    model = m["model"]
    n_features = {s: store.n_features(s) for s in spaces}
    f16 = m.get("dtype") == "float16"
    if model == "categories":
        names = list(m.get("preprocessing", {}).get("names", []))
        if label_names is None:
            raise InputError("space categories needs category labels, which only the embedded collection has", store.path)
        missing = [n for n in names if n not in label_names]
        if missing:
            raise InputError(f"categories {', '.join(missing)} are not labelled in the embedded collection", store.path)
        columns = np.array([label_names.index(n) for n in names])
        return StreamSource(store.path, model, spaces, n_features, None, False, "category labels of the collection", columns)
    if model == "gabor":
        source = make_source("gabor", image_size=image_size, device=device)
        if normalise(source.fingerprint()["preprocessing"]) != normalise(m.get("preprocessing")):
            raise InputError("its Gabor pyramid differs from the kay2008 preset at this image size; cannot rebuild it", store.path)
        return StreamSource(store.path, model, spaces, n_features, source, f16, "Gabor pyramid (kay2008)")
    from features.convnet import load_convnet

    info = m.get("weights") or {}
    kind = info.get("kind")
    if kind == "random":
        weights = "random"
    elif kind == "imagenet":
        weights = "imagenet"
    elif kind == "file":
        weights = info.get("path")
    else:
        raise InputError(f"weights of kind {kind!r} cannot be rebuilt", store.path)
    nodes = m.get("nodes") or {}
    input_size = m.get("preprocessing", {}).get("input_size", [None])[0]
    extractor = load_convnet(model, weights=weights, seed=int(info.get("seed") or 0),
                             layers=[f"{s}={nodes[s]}" if s in nodes else s for s in spaces],
                             device=device, input_size=input_size,
                             aspect=m.get("preprocessing", {}).get("aspect", "stretch"))
    if info.get("state_dict_sha256") and extractor.weights_info.get("state_dict_sha256") != info["state_dict_sha256"]:
        raise InputError(f"the rebuilt {model} has other weights than the store's ({describe_weights(info)})", store.path)
    source = ConvNetSource(extractor, fast=bool(m.get("fast")))
    source.use_fast = bool((m.get("fast_path") or {}).get("used", False))
    return StreamSource(store.path, model, spaces, n_features, source, f16,
                        f"{model} ({describe_weights(info)})"
                        f"{', fast path ' + extractor.fast_plan.describe() if source.use_fast else ''}")


def check_reproduces(stream: StreamSource, store, images: np.ndarray, device: str) -> float:
    """Recompute the store's first rows; InputError unless they match. Returns the max abs difference."""
    if stream.source is None:
        return 0.0
    fresh = stream.features(images, None, device)
    worst = 0.0
    for space in stream.spaces:
        stored = np.asarray(store.load(space)[: len(images)], dtype=np.float32)
        new = fresh[space].cpu().numpy()
        scale = float(np.abs(stored).max()) or 1.0
        diff = float(np.abs(new - stored).max())
        worst = max(worst, diff / scale)
        loose = stream.round_float16 or (stream.source is not None and getattr(stream.source, "use_fast", False))
        ok = np.corrcoef(new.ravel(), stored.ravel())[0, 1] >= 0.999 if loose else diff <= 1e-4 * scale + 1e-6
        if not ok:
            raise InputError(f"the {stream.description} rebuilt from its manifest does not reproduce {space} "
                             f"(max |difference| {diff:.3g} of max |value| {scale:.3g})", store.path)
    return worst
