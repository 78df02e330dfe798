"""Layered ConvNets: named layers of a torchvision network, read in one forward pass.

Layer contract (see docs/DESIGN.md): for ``alexnet`` the seven layers are the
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

Weights: ``"random"`` (``torch.manual_seed(seed)`` before construction, the
model's own init), ``"imagenet"`` (torchvision's file, read from the torch hub
cache only: there is no network) or the path of a state_dict file.
"""
from __future__ import annotations

import copy
import hashlib
import os
from collections import OrderedDict
from dataclasses import dataclass
from difflib import get_close_matches
from pathlib import Path
from typing import Mapping
from urllib.parse import urlparse

import numpy as np
import torch
from torch import nn

from encoding.errors import InputError
from encoding.hardware import fast_path, resolve_device

from .caffenet import CAFFENET_LAYERS, CaffeNet
from .caffenet import INPUT_SIZE as CAFFENET_INPUT_SIZE

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Layer name -> graph node of torchvision's AlexNet (the ReLU outputs).
ALEXNET_LAYERS = OrderedDict(
    conv1="features.1",
    conv2="features.4",
    conv3="features.7",
    conv4="features.9",
    conv5="features.11",
    fc6="classifier.2",
    fc7="classifier.5",
)

#: Pearson r of the fast path against fp32 below which the fast path is not used.
FAST_PATH_MIN_R = 0.999


@dataclass(frozen=True)
class Preprocessing:
    """uint8 (N, H, W, 3) RGB -> normalised float32 (N, 3, S, S), whole image resized."""

    input_size: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def to_dict(self) -> dict:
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
        }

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
        size = (self.input_size, self.input_size)
        if tuple(x.shape[2:]) != size:
            # Resized on the CPU: the antialiased uint8 kernel is CPU-only and moving
            # uint8 to the device is 4x less traffic than float32.
            x = torch.nn.functional.interpolate(x.cpu(), size=size, mode="bilinear", align_corners=False, antialias=True)
        x = x.to(device).contiguous().float().div_(255.0)
        mean = torch.tensor(self.mean, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
        return x.sub_(mean).div_(std)


def state_dict_sha256(state: Mapping[str, torch.Tensor], keys: list[str] | None = None) -> str:
    """sha256 over names, dtypes, shapes and bytes of the tensors (sorted by name)."""
    digest = hashlib.sha256()
    for name in sorted(keys if keys is not None else state):
        t = state[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself: no copy
    return digest.hexdigest()


def file_sha256(path: str | Path, block: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(block), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _build(model: str) -> tuple[nn.Module, int, "OrderedDict[str, str] | None"]:
    """Architecture with its own init, its input size and its named layers (if it has some)."""
    import torchvision

    if model == "caffenet":
        return CaffeNet(), CAFFENET_INPUT_SIZE, CAFFENET_LAYERS
    if model == "alexnet":
        return torchvision.models.alexnet(weights=None), 224, ALEXNET_LAYERS
    available = torchvision.models.list_models(module=torchvision.models)
    if model not in available:
        close = get_close_matches(model, available + ["alexnet", "caffenet"], n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise InputError(f"unknown model {model!r}{hint}; use alexnet, caffenet or a torchvision classification model")
    net = torchvision.models.get_model(model, weights=None)
    try:
        size = int(torchvision.models.get_model_weights(model).DEFAULT.transforms().crop_size[0])
    except Exception:  # a model without published weights: the common ImageNet size
        size = 224
    return net, size, None


def _imagenet_file(model: str) -> tuple[str, Path, str]:
    """(weights enum name, where the torch hub cache keeps its file, download URL)."""
    import torchvision

    if model == "caffenet":
        raise InputError(
            "caffenet has no torchvision ImageNet weights; pass --weights PATH to a CaffeNet state_dict "
            "(e.g. converted from Caffe's bvlc_reference_caffenet)"
        )
    entry = torchvision.models.get_model_weights(model).DEFAULT
    filename = os.path.basename(urlparse(entry.url).path)
    return str(entry), Path(torch.hub.get_dir()) / "checkpoints" / filename, entry.url


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise InputError("weights file does not exist (use random, imagenet or a state_dict file)", path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise InputError(f"cannot be read as a PyTorch state_dict ({type(exc).__name__}: {reason})", path) from None
    # Training scripts often wrap the state_dict with their own bookkeeping.
    for key in ("state_dict", "model_state_dict", "model", "net"):
        if isinstance(obj, Mapping) and isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping) or not obj or not all(torch.is_tensor(v) for v in obj.values()):
        raise InputError("is not a state_dict (a mapping of parameter names to tensors)", path)
    return dict(obj)


def _align_state_dict(
    state: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
) -> tuple[dict[str, torch.Tensor], str, str]:
    """Rename ``state``'s keys to fit ``target``: drop a prefix (``module.``, a siamese
    wrapper's ``base.``) and/or add one (``features.`` for a bare conv trunk).

    Returns the renamed dict with the prefix dropped and the prefix added; picks the
    renaming that fits most tensors (name and shape).
    """
    if all(k in state and tuple(state[k].shape) == tuple(v.shape) for k, v in target.items()):
        return state, "", ""
    # Wrappers add a prefix of one or two components; a bare trunk lacks one.
    dropped = {""} | {".".join(k.split(".")[:n]) + "." for k in state for n in (1, 2) if k.count(".") >= n}
    added = {""} | {k.split(".")[0] + "." for k in target if "." in k}
    best = (-1, state, "", "")
    for drop in sorted(dropped, key=len):
        for add in sorted(added, key=len):
            renamed = {add + k[len(drop):]: v for k, v in state.items() if k.startswith(drop)}
            fits = sum(1 for k, v in renamed.items() if k in target and tuple(target[k].shape) == tuple(v.shape))
            if fits > best[0]:
                best = (fits, renamed, drop, add)
    return best[1], best[2], best[3]


def _load_state_file(skeleton: nn.Module, model: str, path: Path, nodes: list[str]) -> tuple[nn.Module, dict]:
    """The network with ``path``'s tensors; refuse (InputError naming the file) what does not fit.

    ``skeleton`` is the architecture on the meta device: a file that fits it whole
    is assigned without running the init; one that serves only the requested
    layers (a bare conv trunk) fills those, the rest stays zero.
    """
    state = _read_state_dict(path)
    target = skeleton.state_dict()
    renamed, dropped, added = _align_state_dict(state, target)
    missing = [k for k in target if k not in renamed]
    wrong = [
        f"{k} is {tuple(renamed[k].shape)}, {model} needs {tuple(target[k].shape)}"
        for k in target
        if k in renamed and tuple(renamed[k].shape) != tuple(target[k].shape)
    ]
    if wrong:
        raise InputError(f"does not fit {model}: {len(wrong)} tensor(s) of the wrong shape, e.g. {wrong[0]}", path)
    if len(missing) == len(target) or (missing and not _covers(missing, nodes)):
        unexpected = [k for k in state if k not in target]
        extra = f"; its keys look like {', '.join(unexpected[:2])}" if unexpected else ""
        raise InputError(
            f"does not fit {model}: {len(missing)} of {len(target)} tensors missing, e.g. {missing[0]}{extra}", path
        )
    loaded = [k for k in target if k in renamed]
    fitted = {k: renamed[k].to(target[k].dtype) for k in loaded}
    if missing:
        # Tensors the file lacks are zeros: _covers() made sure no requested layer reads them.
        net = skeleton.to_empty(device="cpu")
        with torch.no_grad():
            for t in list(net.parameters()) + list(net.buffers()):
                t.zero_()
        net.load_state_dict(fitted, strict=False)
    else:
        net = skeleton
        net.load_state_dict(fitted, assign=True)
        if any(t.is_meta for t in net.buffers()):  # non-persistent buffers are made by the init
            net = _build_seeded(model, 0)
            net.load_state_dict(fitted)
    info = {
        "kind": "file",
        "path": str(path.resolve()),
        "file_sha256": file_sha256(path),
        "state_dict_sha256": state_dict_sha256(net.state_dict(), loaded),
    }
    if dropped or added:
        info["renamed"] = {"dropped_prefix": dropped, "added_prefix": added}
    if missing:
        info["partial"] = (
            f"file holds {len(loaded)} of {len(target)} tensors; the requested layers use only those "
            "(the others are left at zero)"
        )
    ignored = len(state) - len(loaded)
    if ignored:
        info["ignored_tensors"] = ignored
    return net.eval(), info


def _build_seeded(model: str, seed: int) -> nn.Module:
    """The architecture with its own init after ``torch.manual_seed(seed)``, leaving the caller's RNG alone."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _build(model)[0].eval()


def _covers(missing: list[str], nodes: list[str]) -> bool:
    """True when no missing tensor belongs to a module that runs before the deepest node.

    Checked by prefix: a file with only the conv trunk (``features.*``) covers nodes
    inside ``features``, never ``classifier.*``.
    """
    missing_top = {k.split(".")[0] for k in missing}
    return all(node.split(".")[0] not in missing_top for node in nodes)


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
    ):
        from torchvision.models.feature_extraction import create_feature_extractor

        self.model = model
        self.nodes = OrderedDict(nodes)
        self.layers = list(nodes)
        self.input_size = int(input_size)
        self.preprocessing = Preprocessing(self.input_size)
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
        :func:`encoding.hardware.fast_path` picks it from what ``device`` runs natively.

    Raises
    ------
    InputError
        Unknown model or layer, ImageNet weights not cached, a weights file that
        does not fit the architecture.
    """
    from torchvision.models.feature_extraction import get_graph_node_names

    device = resolve_device(device)
    # Layers and weights files are checked against a skeleton on the meta device
    # (no memory, no init), so that wrong input is refused at once.
    with torch.device("meta"):
        skeleton, size, named = _build(model)
    nodes = _resolve_layers(model, named, layers, get_graph_node_names(skeleton.eval())[1])
    weights_str = str(weights)
    if weights_str == "random":
        net = _build_seeded(model, seed)
        info = {"kind": "random", "seed": int(seed), "init": f"{type(net).__name__}'s own init after torch.manual_seed"}
        info["state_dict_sha256"] = state_dict_sha256(net.state_dict())
    elif weights_str == "imagenet":
        name, cached, url = _imagenet_file(model)
        if not cached.is_file():
            raise InputError(
                f"ImageNet weights {name} are not in the torch hub cache and there is no network: "
                f"download {url} elsewhere and put it at {cached} (or set TORCH_HOME), "
                f"or pass --weights PATH to a state_dict file"
            )
        net, info = _load_state_file(skeleton, model, cached, list(nodes.values()))
        info.update(kind="imagenet", name=name)
    else:
        net, info = _load_state_file(skeleton, model, Path(weights_str), list(nodes.values()))
    return LayeredConvNet(model, net, nodes, input_size or size, info, device, compute_dtype)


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
