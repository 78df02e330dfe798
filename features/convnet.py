"""Layered ConvNets: named layers of a torchvision network, read in one forward pass.

Layer contract (docs/formats.md): for ``alexnet`` the seven layers are the
ReLU outputs ``features.1`` (conv1), ``features.4`` (conv2), ``features.7``
(conv3), ``features.9`` (conv4), ``features.11`` (conv5), ``classifier.2``
(fc6) and ``classifier.5`` (fc7), taken with
:func:`torchvision.models.feature_extraction.create_feature_extractor`; for
``caffenet`` the same seven names (:data:`features.caffenet.CAFFENET_LAYERS`).
Any other torchvision classification model is read at graph node names, which
must be given (``layers=["layer2", "avgpool"]`` or ``["pool=avgpool"]``): a
default of "every ReLU" would be dozens of layers for a ResNet.

Preprocessing (contract): the whole image (never cropped: the subject saw all
of it) is resized to the network's input size with antialiased bilinear
interpolation, on the uint8 image as torchvision and PIL resize uint8 images,
then scaled to [0, 1] and normalised with the ImageNet mean and std.

Weights: ``"random"``, ``"imagenet"`` or a state_dict file (:mod:`features.weights`).
"""
from __future__ import annotations

import copy
from collections import OrderedDict
from dataclasses import dataclass
from difflib import get_close_matches
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from encoding.base.errors import InputError
from encoding.base.hardware import fast_path, resolve_device
from features.weights import build_architecture, load_weights

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: How a non-square image becomes the network's square input (:class:`Preprocessing`).
ASPECTS = ("stretch", "pad")

#: Pearson r of the fast path against fp32 below which the fast path is not used.
FAST_PATH_MIN_R = 0.999


@dataclass(frozen=True)
class Preprocessing:
    """uint8 (N, H, W, 3) RGB -> normalised float32 (N, 3, S, S), whole image resized.

    ``aspect``: a non-square image is ``"stretch"``-ed to the square input (the
    default, as the seed's square stimuli need nothing else), or ``"pad"``-ded
    to a square first, centred on the ImageNet mean colour (0 after
    normalisation), so its aspect ratio is kept.
    """

    input_size: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    aspect: str = "stretch"

    def __post_init__(self):
        if self.aspect not in ASPECTS:
            raise InputError(f"--resize must be one of {', '.join(ASPECTS)}, got {self.aspect!r}")

    def to_dict(self) -> dict:
        if self.aspect == "pad":
            padded = {"resize": "whole image padded to a square with the ImageNet mean colour (centred), then "
                                "resized to input_size (never cropped; aspect ratio kept)", "aspect": "pad"}
        else:
            padded = {}
        return {
            "resize": "whole image to input_size (never cropped; aspect ratio not kept)",
            "input_size": [self.input_size, self.input_size],
            "interpolation": "bilinear",
            "antialias": True,
            "resize_on": "uint8 image, rounded (as torchvision/PIL resize uint8 images)",
            "function": "torch.nn.functional.interpolate(align_corners=False, antialias=True)",
            "scale": "x / 255 -> [0, 1]",
            "mean": list(self.mean),
            "std": list(self.std),
        } | padded

    def __call__(self, images: np.ndarray | torch.Tensor, device: str | torch.device = "cpu") -> torch.Tensor:
        """Return the network input, float32 (B, 3, S, S) on ``device``, contiguous NCHW."""
        if not torch.is_tensor(images):
            images = np.asarray(images)
            if not images.flags.writeable:  # a read-only memmap; torch wants writable memory
                images = images.copy()
        x = torch.as_tensor(images)
        if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
            raise InputError(f"images must be uint8 (N, H, W, 3) RGB, got {x.dtype} {tuple(x.shape)}")
        # NHWC viewed as NCHW is channels_last, the layout of torch's fast uint8 resize.
        x = x.permute(0, 3, 1, 2)
        if self.aspect == "pad" and x.shape[2] != x.shape[3]:
            x = self._pad_to_square(x)
        size = (self.input_size, self.input_size)
        if tuple(x.shape[2:]) != size:
            # Resized on the CPU: the antialiased uint8 kernel is CPU-only and moving
            # uint8 to the device is 4x less traffic than float32.
            x = torch.nn.functional.interpolate(x.cpu(), size=size, mode="bilinear", align_corners=False, antialias=True)
        x = x.to(device).contiguous().float().div_(255.0)
        mean = torch.tensor(self.mean, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        return x.sub_(mean).div_(std)

    def _pad_to_square(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2:]
        side = max(h, w)
        fill = torch.tensor([round(255 * m) for m in self.mean], dtype=torch.uint8).view(1, 3, 1, 1)
        out = fill.expand(x.shape[0], 3, side, side).contiguous(memory_format=torch.channels_last)
        top, left = (side - h) // 2, (side - w) // 2
        out[:, :, top : top + h, left : left + w] = x
        return out



def _no_inplace(graph_module: torch.fx.GraphModule) -> torch.fx.GraphModule:
    """Make every in-place op out-of-place, so that no returned node is overwritten later.

    torchvision's AlexNet ReLUs are ``inplace=True``: a node read *before* a ReLU
    (a conv output) would otherwise hold the ReLU's output.
    """
    for module in graph_module.modules():
        if getattr(module, "inplace", False) is True:
            module.inplace = False
    for node in graph_module.graph.nodes:
        if node.op == "call_function" and node.kwargs.get("inplace") is True:
            node.kwargs = {**node.kwargs, "inplace": False}
    graph_module.recompile()
    return graph_module


def _resolve_layers(
    model: str, named: "OrderedDict[str, str] | None", layers: list[str] | None, graph_nodes: list[str]
) -> "OrderedDict[str, str]":
    """Layer name -> graph node, from ``layers`` (names, node names or ``name=node``)."""
    if layers is None:
        if named is None:
            relus = [n for n in graph_nodes if "relu" in n.split(".")[-1].lower()][:6]
            raise InputError(
                f"{model}: pass the graph nodes to read with --layers (e.g. {', '.join(relus) or graph_nodes[-2]}); "
                f"torchvision.models.feature_extraction.get_graph_node_names lists all {len(graph_nodes)}"
            )
        return OrderedDict(named)
    out = OrderedDict()
    for item in layers:
        name, _, node = item.partition("=")
        node = node or (named or {}).get(name, name)
        # A module name (e.g. "layer1") is its last node, as create_feature_extractor reads it.
        if node not in graph_nodes and not any(n.startswith(node + ".") for n in graph_nodes):
            close = get_close_matches(node, list(named or {}) + graph_nodes, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise InputError(f"{model} has no layer or graph node {node!r}{hint}")
        if name in out:
            raise InputError(f"layer {name!r} is listed twice")
        out[name] = node
    if not out:
        raise InputError("no layers given")
    return out


class LayeredConvNet:
    """A network whose named layers are returned, flattened, in one forward pass.

    Built by :func:`load_convnet`. ``net(images_uint8)`` returns
    ``{layer: float32 tensor (B, p)}`` in (C, H, W) order on ``device``.
    """

    def __init__(
        self,
        model: str,
        net: nn.Module,
        nodes: "OrderedDict[str, str]",
        input_size: int,
        weights_info: dict,
        device: torch.device,
        compute_dtype: str | None = None,
        aspect: str = "stretch",
    ):
        from torchvision.models.feature_extraction import create_feature_extractor

        self.model = model
        self.nodes = OrderedDict(nodes)
        self.layers = list(nodes)
        self.input_size = int(input_size)
        self.preprocessing = Preprocessing(self.input_size, aspect=aspect)
        self.weights_info = dict(weights_info)
        self.device = device
        self.fast_plan = fast_path(device, fast=True, dtype=compute_dtype)
        self._net = net.eval().to(device)
        self._graph = _no_inplace(create_feature_extractor(self._net, {n: k for k, n in nodes.items()})).eval()
        self._fast_graph = None
        with torch.inference_mode():
            probe = self._graph(torch.zeros(1, 3, self.input_size, self.input_size, device=device))
        self.layer_shapes = {k: tuple(int(s) for s in probe[k].shape[1:]) for k in self.layers}

    def __repr__(self) -> str:
        return f"LayeredConvNet({self.model!r}, layers={self.layers}, weights={self.weights_info.get('kind')})"

    def n_features(self, layer: str) -> int:
        return int(np.prod(self.layer_shapes[layer]))

    def _fast(self) -> nn.Module:
        """A channels_last copy in the fast dtype, built once (the fp32 graph stays exact)."""
        if self._fast_graph is None:
            memo = {}
            if self.fast_plan.reduced:
                # Cast once: under autocast alone every batch recasts all weights
                # (fc6 alone is 38M), measured at half the fast path's speed. The
                # memo makes deepcopy take the cast tensors instead of copying fp32 ones.
                dtype = self.fast_plan.torch_dtype
                for t in list(self._net.parameters()) + list(self._net.buffers()):
                    if t.is_floating_point():
                        cast = t.detach().to(dtype)
                        memo[id(t)] = nn.Parameter(cast, requires_grad=False) if isinstance(t, nn.Parameter) else cast
            net = copy.deepcopy(self._net, memo)
            if self.fast_plan.channels_last:
                net = net.to(memory_format=torch.channels_last)
            from torchvision.models.feature_extraction import create_feature_extractor

            graph = create_feature_extractor(net, {n: k for k, n in self.nodes.items()})
            self._fast_graph = _no_inplace(graph).eval()
        return self._fast_graph

    def forward_raw(self, images, fast: bool = False) -> dict[str, torch.Tensor]:
        """Unflattened layer outputs on ``device``; fast ones in the fast dtype and layout."""
        x = self.preprocessing(images, self.device)
        with torch.inference_mode():
            if not fast:
                return self._graph(x)
            if self.fast_plan.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            if not self.fast_plan.reduced:
                return self._fast()(x)
            # autocast keeps the ops it deems precision-sensitive in float32.
            dtype = self.fast_plan.torch_dtype
            with torch.autocast(self.device.type, dtype=dtype):
                return self._fast()(x.to(dtype))

    def extract_into(self, images, out: Mapping[str, torch.Tensor], fast: bool = False) -> None:
        """Write each layer into ``out[layer]`` ((B, p) tensors, any dtype/device, e.g. a memmap).

        One copy per layer does the cast, the layout change and the transfer.
        """
        raw = self.forward_raw(images, fast)
        for layer in self.layers:
            dest = out[layer]
            dest.view((dest.shape[0],) + self.layer_shapes[layer]).copy_(raw[layer])

    def __call__(self, images, fast: bool = False) -> dict[str, torch.Tensor]:
        raw = self.forward_raw(images, fast)
        result = {}
        for layer in self.layers:
            v = raw[layer]
            if v.dtype == torch.float32 and v.is_contiguous():
                result[layer] = v.reshape(v.shape[0], -1)
            else:
                flat = torch.empty((v.shape[0], self.n_features(layer)), dtype=torch.float32, device=v.device)
                flat.view(v.shape).copy_(v)
                result[layer] = flat
        return result


def load_convnet(
    model: str,
    weights: str | Path = "random",
    seed: int = 0,
    layers: list[str] | None = None,
    device: str | torch.device = "cpu",
    input_size: int | None = None,
    compute_dtype: str | None = None,
    aspect: str = "stretch",
) -> LayeredConvNet:
    """Build ``model`` with ``weights`` and return a :class:`LayeredConvNet`.

    Parameters
    ----------
    model : str
        ``"alexnet"``, ``"caffenet"`` or a torchvision classification model name.
    weights : str or Path
        ``"random"`` (seeded), ``"imagenet"`` (torchvision's, from the torch hub
        cache) or the path of a state_dict file.
    seed : int
        Seed of the random init (``weights="random"``).
    layers : list of str, optional
        Layer names (``conv1`` ...), graph node names, or ``name=node``. Default:
        the seven layers of alexnet/caffenet; required for other models.
    device : str or torch.device
    input_size : int, optional
        Override the network's input size (224 alexnet, 227 caffenet).
    compute_dtype : {"bfloat16", "float16", "float32"}, optional
        Force the dtype of the fast path (``net(images, fast=True)``); by default
        :func:`encoding.base.hardware.fast_path` picks it from what ``device`` runs natively.
    aspect : {"stretch", "pad"}
        How a non-square image becomes the square input (:class:`Preprocessing`).

    Raises
    ------
    InputError
        Unknown model or layer, ImageNet weights not cached, a weights file that
        does not fit the architecture.
    """
    from torchvision.models.feature_extraction import get_graph_node_names

    device = resolve_device(device)
    Preprocessing(1, aspect=aspect)  # a wrong aspect is refused before the network is built
    # Layers and weights files are checked against a skeleton on the meta device
    # (no memory, no init), so that wrong input is refused at once.
    with torch.device("meta"):
        skeleton, size, named = build_architecture(model)
    nodes = _resolve_layers(model, named, layers, get_graph_node_names(skeleton.eval())[1])
    net, info = load_weights(model, weights, seed, skeleton, list(nodes.values()))
    return LayeredConvNet(model, net, nodes, input_size or size, info, device, compute_dtype, aspect)


def fast_path_agreement(extractor: LayeredConvNet, images, batch_size: int = 16) -> dict[str, float]:
    """Pearson r, per layer, of fast-path against fp32 activations (all images and units pooled)."""
    sums = {k: np.zeros(6) for k in extractor.layers}  # n, sum x, sum y, sum xx, sum yy, sum xy
    for start in range(0, len(images), batch_size):
        batch = np.asarray(images[start : start + batch_size])
        exact, fast = extractor(batch), extractor(batch, fast=True)
        for k in extractor.layers:
            x = exact[k].cpu().numpy().ravel()
            y = fast[k].cpu().numpy().ravel()
            # sums in float64; products through BLAS (float32 accumulation errs ~1e-7 relative)
            sums[k] += [x.size, x.sum(dtype=np.float64), y.sum(dtype=np.float64), x @ x, y @ y, x @ y]
    result = {}
    for k, (n, sx, sy, sxx, syy, sxy) in sums.items():
        var = (sxx - sx * sx / n) * (syy - sy * sy / n)
        result[k] = float((sxy - sx * sy / n) / np.sqrt(var)) if var > 0 else float("nan")
    return result
