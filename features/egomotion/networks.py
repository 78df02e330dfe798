"""Siamese networks of the seed: a base CNN (BCNN) with shared weights, a top CNN (TCNN).

Both images of a pair pass through the same BCNN; their features are
concatenated (along channels) and the TCNN predicts the transformation
between them, one softmax head per dimension. For evaluation the BCNN is
kept and a fresh top (``F500-D-Op``) is trained on labelled images.

Digits: BCNN ``C96-P-C256-P`` (5x5 kernels, 2x2 pooling), TCNN ``F1000-D-Op``.
Natural images: BCNN = CaffeNet conv1-conv5 (:func:`features.caffenet.caffenet_trunk`
up to relu5, so a trained trunk loads into ``CaffeNet().features``), TCNN
``C256-C128-F500-D-Op`` with 3x3 kernels of stride 2: the seed's KITTI model
concatenates the two conv5 maps (before pool5) and convolves them with
stride 2 (its ``conv6``/``conv7``); padding 1 here keeps small crops valid.
The scaled variant that learns within CPU minutes replaces that TCNN by a
correlation of the two maps (:mod:`features.egomotion.correlation`).
"""
from __future__ import annotations

import torch
from torch import nn

from features.caffenet import caffenet_trunk
from features.egomotion.correlation import correlation_siamese
from features.egomotion.notation import LayerDefaults, build_network, output_shape
from features.egomotion.siamese import NATURAL_HEADS, SiameseNet, he_init  # noqa: F401  (re-exported: the networks' base pieces)

DIGIT_BCNN = "C96-P-C256-P"
DIGIT_TCNN = "F1000-D-Op"
DIGIT_SIZE = 28
#: Relative translation along X and Y in {-3..3} (7 classes), rotation in 20 bins of 3 degrees.
DIGIT_HEADS = {"tx": 7, "ty": 7, "rotation": 20}

NATURAL_TCNN = "C256-C128-F500-D-Op"
NATURAL_TCNN_DEFAULTS = LayerDefaults(conv_kernel=3, conv_stride=2, conv_padding=1)

#: The top network trained on labelled images over a frozen (or, for scratch, trainable) BCNN.
FINETUNE_TOP = "F500-D-Op"

#: Digit pixels are scaled to [0, 1] and standardised with the MNIST mean and sd, so the
#: unnormalised networks of the seed (no batch norm) train at one learning rate.
MNIST_MEAN, MNIST_STD = 0.1307, 0.3081
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Classifier(nn.Module):
    """BCNN followed by a single-head top network: ``forward(x)`` returns class logits."""

    def __init__(self, base: nn.Module, top: nn.Module, head: str = "label"):
        super().__init__()
        self.base = base
        self.top = top
        self.head = head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.top(self.base(x))[self.head]


def digit_bcnn() -> nn.Sequential:
    """``C96-P-C256-P`` for 1x28x28 digits; output (256, 4, 4)."""
    return build_network(DIGIT_BCNN, (1, DIGIT_SIZE, DIGIT_SIZE))


def digit_siamese(with_top: bool = True) -> SiameseNet:
    """The digit egomotion network (``with_top=False``: the BCNN alone, for slowness)."""
    base = digit_bcnn()
    c, h, w = output_shape(base, (1, DIGIT_SIZE, DIGIT_SIZE))
    top = build_network(DIGIT_TCNN, (2 * c, h, w), heads=DIGIT_HEADS) if with_top else None
    return SiameseNet(base, top)


def natural_trunk() -> nn.Sequential:
    """CaffeNet conv1-pool5 with He initialisation (the egomotion network's starting point)."""
    return he_init(caffenet_trunk())


NATURAL_TOPS = ("correlation", "concat")


def natural_siamese(crop_size: int, top: str | None = "concat") -> SiameseNet:
    """CaffeNet conv1-relu5 twice (He init) and a top network on the two conv5 maps.

    ``top``: ``"concat"``, the seed's ``C256-C128-F500-D-Op`` on the
    concatenated maps; ``"correlation"``, the scaled variant of
    :mod:`features.egomotion.correlation`; ``None``, no top (slowness).
    The base is the trunk without pool5 (which has no weights), so its
    state_dict is the trunk's and loads into ``CaffeNet().features``.
    """
    base = natural_trunk()[:-1]
    if top is None:
        return SiameseNet(base, None)
    if top == "correlation":
        return correlation_siamese(base, crop_size)
    if top != "concat":
        raise ValueError(f"unknown top network {top!r} (choose from {', '.join(NATURAL_TOPS)})")
    c, h, w = output_shape(base, (3, crop_size, crop_size))
    tcnn = build_network(NATURAL_TCNN, (2 * c, h, w), heads=NATURAL_HEADS, defaults=_natural_tcnn_defaults(h))
    return SiameseNet(base, he_init(tcnn))


def _natural_tcnn_defaults(conv5_size: int) -> LayerDefaults:
    """The seed's stride-2 TCNN convolutions for 227-pixel crops (13x13 conv5); stride 1 below 9x9.

    The fully connected layer reads the motion off *where* features moved
    (a position-weighted difference of the two maps is linear in the shift).
    Two stride-2 convolutions leave a small crop's 5x5 conv5 at 2x2 or 1x1,
    where that first-order cue is gone and training sits at chance
    (observed: loss flat at 4 ln 20 for 300+ iterations at 67-99 px crops).
    """
    return NATURAL_TCNN_DEFAULTS if conv5_size >= 9 else LayerDefaults(conv_kernel=3, conv_stride=1, conv_padding=1)


def finetune_classifier(base: nn.Module, input_shape: tuple[int, ...], n_classes: int) -> Classifier:
    """BCNN-``F500-D-Op`` with one head of ``n_classes``."""
    shape = output_shape(base, input_shape)
    return Classifier(base, build_network(FINETUNE_TOP, shape, heads={"label": n_classes}))


def normalize_digits(images: torch.Tensor) -> torch.Tensor:
    """uint8 or [0, 1] digits (N, 28, 28) or (N, 1, 28, 28) -> standardised float (N, 1, 28, 28)."""
    x = images.float()
    if images.dtype == torch.uint8:
        x = x / 255.0
    if x.dim() == 3:
        x = x.unsqueeze(1)
    return (x - MNIST_MEAN) / MNIST_STD


def normalize_rgb(images: torch.Tensor) -> torch.Tensor:
    """[0, 1] float (N, 3, H, W) -> ImageNet-normalised, as ``p2v extract`` feeds CaffeNet."""
    mean = torch.tensor(IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
    return (images - mean) / std
