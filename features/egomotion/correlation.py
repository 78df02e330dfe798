"""The natural-image egomotion network's scaled variant: a correlation top (FlowNet-C's) over the seed's BCNN.

Why a variant (measured, docs/egomotion_quick_natural/README.md): the seed's
top network concatenates the two conv5 maps and convolves them. A pan is then
read off *where* features moved, and on a digit alone on black the
position-weighted difference of the two maps is linear in the shift (the digit
networks learn it in minutes). A natural crop is texture from edge to edge:
that first-order cue is gone, the top must learn to *compare* features across
positions, and ReLU convolutions of a concatenation learn products slowly. On
2 CPU cores the seed's net stayed at chance on pan and roll for 4,000
iterations. Here the comparison is given: the top sees, per position ``p`` and
displacement ``d`` (``|d| <= D`` cells), the cosine similarity of the first
view's features at ``p`` and the second's at ``p + d`` (Dosovitskiy et al.
2015, FlowNet's correlation layer), and convolutions over positions turn that
displacement field into pan (its mean), zoom (its divergence) and roll (its
curl).

The base network is unchanged (CaffeNet conv1-conv5, shared weights), so a
trained base loads into ``CaffeNet().features`` as the seed's would; only the
top, discarded after pretraining, differs. The seed's concatenating top stays
available (``p2v egomotion pretrain --data natural --top concat``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from features.egomotion.notation import build_network, output_shape
from features.egomotion.siamese import NATURAL_HEADS, SiameseNet, he_init

#: BCNN layers whose two maps are correlated, and the largest displacement (in cells of that map):
#: conv2 (stride 8) for where things moved to within a few pixels, conv5 (stride 16) for the whole trunk.
CORRELATION_LEVELS = {"relu2": 4, "relu5": 2}


def correlation(fa: torch.Tensor, fb: torch.Tensor, max_displacement: int) -> torch.Tensor:
    """Cosine similarity of ``fa`` at p and ``fb`` at p + d for every |dy|, |dx| <= ``max_displacement``.

    (N, C, H, W) twice -> (N, (2D+1)^2, H, W), displacements in row-major
    order (dy outer, dx inner); positions whose partner falls outside the map
    get 0. All position pairs come from one batched matrix product (the maps
    are small: 11 x 11 at most here), and the (2D+1)^2 neighbours are gathered
    from it: 20x faster on a CPU than a loop over displacements.
    """
    d = max_displacement
    n, _, h, w = fa.shape
    na, nb = F.normalize(fa.float(), dim=1), F.normalize(fb.float(), dim=1)
    every = torch.bmm(na.flatten(2).transpose(1, 2), nb.flatten(2))  # (N, HW, HW): a's p against b's q
    y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    dy, dx = torch.meshgrid(torch.arange(-d, d + 1), torch.arange(-d, d + 1), indexing="ij")
    qy, qx = y.reshape(-1, 1) + dy.reshape(1, -1), x.reshape(-1, 1) + dx.reshape(1, -1)  # (HW, K)
    inside = ((qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)).to(fa.device)
    q = (qy.clamp(0, h - 1) * w + qx.clamp(0, w - 1)).to(fa.device)
    return (every.gather(2, q.expand(n, -1, -1)) * inside).transpose(1, 2).reshape(n, -1, h, w)


class CorrelationTop(nn.Module):
    """Per level: two 3x3 convolutions (batch-normalised) over the correlation maps; then ``F500-D-Op``."""

    def __init__(self, level_shapes: dict[str, tuple[int, int]], displacements: dict[str, int], heads: dict[str, int]):
        super().__init__()
        self.displacements = dict(displacements)
        branches = {}
        width = 0
        for level, (h, w) in level_shapes.items():
            k = (2 * self.displacements[level] + 1) ** 2
            stride = 2 if min(h, w) >= 9 else 1
            branches[level] = nn.Sequential(
                nn.Conv2d(k, 128, 3, stride=stride, padding=1), nn.BatchNorm2d(128), nn.ReLU(),
                nn.Conv2d(128, 64, 3, padding=1), nn.BatchNorm2d(64), nn.ReLU(), nn.Flatten(),
            )
            width += output_shape(branches[level], (k, h, w))[0]
        self.branches = nn.ModuleDict(branches)
        self.head = build_network("F500-D-Op", (width,), heads=heads)

    def forward(self, maps: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
        parts = [branch(correlation(*maps[level], self.displacements[level])) for level, branch in self.branches.items()]
        return self.head(torch.cat(parts, 1))


class CorrelationSiamese(SiameseNet):
    """The seed's BCNN (shared weights) with a :class:`CorrelationTop`; ``forward(a, b)`` as :class:`SiameseNet`."""

    def __init__(self, base: nn.Sequential, top: CorrelationTop):
        super().__init__(base, top)
        names = list(base._modules)
        self.cuts = {level: names.index(level) + 1 for level in top.displacements}

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        x, start, maps = torch.cat([a, b], 0), 0, {}
        for level, cut in sorted(self.cuts.items(), key=lambda kv: kv[1]):
            x = self.base[start:cut](x)
            start = cut
            maps[level] = x.chunk(2)
        return self.top(maps)


def correlation_siamese(base: nn.Sequential, crop_size: int, levels: dict[str, int] = CORRELATION_LEVELS) -> CorrelationSiamese:
    """``base`` (CaffeNet conv1-relu5) with a correlation top at ``levels`` for crops of ``crop_size``."""
    names = list(base._modules)
    shapes = {}
    for level in levels:
        if level not in names:
            raise ValueError(f"the base network has no layer {level!r}")
        shapes[level] = output_shape(base[: names.index(level) + 1], (3, crop_size, crop_size))[1:]
    return CorrelationSiamese(base, he_init(CorrelationTop(shapes, levels, NATURAL_HEADS)))
