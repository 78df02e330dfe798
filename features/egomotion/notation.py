"""The seed's network notation, parsed into torch modules.

Agrawal, Carreira & Malik (2015) write networks as dash-separated layers:
``Ck`` a convolution with k filters, ``Fk`` a fully connected layer with k
units, ``P`` max pooling, ``D`` dropout and ``Op`` the output layer (one softmax
head per predicted quantity). Every ``C`` and ``F`` is followed by a ReLU, as in
the seed's Caffe models. So the digit networks are ``C96-P-C256-P`` (base) and
``F1000-D-Op`` (top), the natural-image top network ``C256-C128-F500-D-Op``.

The seed leaves kernel sizes, strides and padding to the text; here they come
from :class:`LayerDefaults`, and a token may override them inline:
``C96k11s4`` (kernel 11, stride 4), ``C256k3p1`` (padding 1), ``P3s2``
(3x3 pooling, stride 2), ``D0.3`` (dropout probability 0.3).
"""
from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import nn

from encoding.base.errors import InputError

_TOKEN = {
    "C": re.compile(r"^C(?P<k>\d+)(?:k(?P<kernel>\d+))?(?:s(?P<stride>\d+))?(?:p(?P<pad>\d+))?$"),
    "F": re.compile(r"^F(?P<k>\d+)$"),
    "P": re.compile(r"^P(?P<kernel>\d+)?(?:s(?P<stride>\d+))?$"),
    "D": re.compile(r"^D(?P<p>0?\.\d+)?$"),
    "O": re.compile(r"^Op$"),
}


@dataclass(frozen=True)
class LayerDefaults:
    """Kernel sizes and rates for tokens that do not give their own."""

    conv_kernel: int = 5
    conv_stride: int = 1
    conv_padding: int = 0
    pool_kernel: int = 2
    pool_stride: int = 2
    dropout: float = 0.5


@dataclass(frozen=True)
class LayerSpec:
    """One parsed token: ``kind`` is ``conv``, ``fc``, ``pool``, ``dropout`` or ``output``."""

    kind: str
    units: int = 0
    kernel: int = 0
    stride: int = 0
    padding: int = 0
    p: float = 0.0


def parse_notation(spec: str, defaults: LayerDefaults = LayerDefaults()) -> list[LayerSpec]:
    """Parse ``"C96-P-C256-P"`` into a list of :class:`LayerSpec`.

    Raises :class:`InputError` on an unknown token, on ``Op`` anywhere but
    last, and on an empty specification.
    """
    tokens = [t.strip() for t in spec.split("-")]
    if not spec.strip() or any(not t for t in tokens):
        raise InputError(f"empty layer in network notation {spec!r}")
    layers: list[LayerSpec] = []
    for i, token in enumerate(tokens):
        match = _TOKEN.get(token[0]).match(token) if token[0] in _TOKEN else None
        if match is None:
            raise InputError(
                f"unknown layer {token!r} in network notation {spec!r} (use Ck, Fk, P, D, Op)"
            )
        g = match.groupdict()
        kind = token[0]
        if kind == "C":
            layers.append(
                LayerSpec(
                    "conv",
                    units=int(g["k"]),
                    kernel=int(g["kernel"] or defaults.conv_kernel),
                    stride=int(g["stride"] or defaults.conv_stride),
                    padding=int(g["pad"] if g["pad"] is not None else defaults.conv_padding),
                )
            )
        elif kind == "F":
            layers.append(LayerSpec("fc", units=int(g["k"])))
        elif kind == "P":
            layers.append(
                LayerSpec(
                    "pool",
                    kernel=int(g["kernel"] or defaults.pool_kernel),
                    stride=int(g["stride"] or defaults.pool_stride),
                )
            )
        elif kind == "D":
            layers.append(LayerSpec("dropout", p=float(g["p"]) if g["p"] else defaults.dropout))
        else:
            if i != len(tokens) - 1:
                raise InputError(f"Op must be the last layer of {spec!r}")
            layers.append(LayerSpec("output"))
    return layers


class OutputHeads(nn.Module):
    """The seed's ``Op``: one linear (softmax) head per predicted quantity.

    ``forward`` returns ``{name: logits}`` in the order the heads were given.
    """

    def __init__(self, in_features: int, heads: dict[str, int]):
        super().__init__()
        if not heads:
            raise InputError("Op needs at least one output head")
        self.heads = nn.ModuleDict({name: nn.Linear(in_features, n) for name, n in heads.items()})

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: head(x) for name, head in self.heads.items()}


def build_network(
    spec: str,
    input_shape: tuple[int, ...],
    heads: dict[str, int] | None = None,
    defaults: LayerDefaults = LayerDefaults(),
) -> nn.Sequential:
    """Build the network a notation describes, for inputs of ``input_shape``.

    Parameters
    ----------
    spec
        Seed notation, e.g. ``"C96-P-C256-P"`` or ``"F1000-D-Op"``.
    input_shape
        Shape of one input without the batch axis: ``(C, H, W)`` for
        images or feature maps, ``(F,)`` for vectors. A fully connected layer
        after a map flattens it first.
    heads
        Output head sizes for ``Op`` (``{"tx": 7, "ty": 7, "rot": 20}``).
    defaults
        Kernel sizes and rates for tokens that do not give their own.

    Returns
    -------
    nn.Sequential
        Named as the seed names layers: ``conv1``, ``relu1``, ``pool1``, ...,
        ``fc1``, ``relu_fc1``, ``drop1``, ``flatten``, ``output``.
    """
    layers = parse_notation(spec, defaults)
    if any(l.kind == "output" for l in layers) and not heads:
        raise InputError(f"{spec!r} ends in Op but no output heads were given")
    modules: OrderedDict[str, nn.Module] = OrderedDict()
    shape = tuple(int(s) for s in input_shape)
    counts = {"conv": 0, "fc": 0, "pool": 0, "dropout": 0}

    def flat() -> int:
        n = 1
        for s in shape:
            n *= s
        return n

    for layer in layers:
        if layer.kind in ("fc", "output") and len(shape) > 1:
            modules["flatten"] = nn.Flatten()
            shape = (flat(),)
        if layer.kind in ("conv", "pool") and len(shape) != 3:
            raise InputError(f"{spec!r}: a {layer.kind} layer needs a (C, H, W) input, got {shape}")
        if layer.kind == "conv":
            counts["conv"] += 1
            i = counts["conv"]
            modules[f"conv{i}"] = nn.Conv2d(shape[0], layer.units, layer.kernel, layer.stride, layer.padding)
            modules[f"relu{i}"] = nn.ReLU()
            h = (shape[1] + 2 * layer.padding - layer.kernel) // layer.stride + 1
            w = (shape[2] + 2 * layer.padding - layer.kernel) // layer.stride + 1
            shape = (layer.units, h, w)
        elif layer.kind == "pool":
            counts["pool"] += 1
            modules[f"pool{counts['pool']}"] = nn.MaxPool2d(layer.kernel, layer.stride)
            h = (shape[1] - layer.kernel) // layer.stride + 1
            w = (shape[2] - layer.kernel) // layer.stride + 1
            shape = (shape[0], h, w)
        elif layer.kind == "fc":
            counts["fc"] += 1
            i = counts["fc"]
            modules[f"fc{i}"] = nn.Linear(shape[0], layer.units)
            modules[f"relu_fc{i}"] = nn.ReLU()
            shape = (layer.units,)
        elif layer.kind == "dropout":
            counts["dropout"] += 1
            modules[f"drop{counts['dropout']}"] = nn.Dropout(layer.p)
        else:
            modules["output"] = OutputHeads(shape[0], heads)
        if any(s <= 0 for s in shape):
            raise InputError(f"{spec!r}: input {tuple(input_shape)} shrinks to {shape}; use a larger input")
    return nn.Sequential(modules)


def output_shape(net: nn.Module, input_shape: tuple[int, ...]) -> tuple[int, ...]:
    """Shape of ``net``'s output for one input of ``input_shape`` (batch axis dropped)."""
    with torch.no_grad():
        was_training = net.training
        net.eval()
        param = next(net.parameters(), None)
        device = param.device if param is not None else torch.device("cpu")
        out = net(torch.zeros((1, *input_shape), device=device))
        net.train(was_training)
    if isinstance(out, dict):
        raise InputError("output_shape: network ends in output heads")
    return tuple(out.shape[1:])
