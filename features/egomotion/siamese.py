"""The siamese base pieces every egomotion network is built from: the shared-weight pair network, the He
initialisation and the natural-image heads. :mod:`.networks` (the seed's networks) and :mod:`.correlation`
(the scaled top) both build on them, so neither needs the other's module for its parts.
"""
from __future__ import annotations

import torch
from torch import nn

from features.egomotion.notation import OutputHeads

#: The natural-image egomotion heads: 20 bins each of pan (tx, ty), zoom and roll.
NATURAL_HEADS = {"tx": 20, "ty": 20, "zoom": 20, "rotation": 20}


class SiameseNet(nn.Module):
    """BCNN applied to both images (shared weights), TCNN on the concatenated features.

    ``forward(a, b)`` returns the TCNN's output (``{head: logits}``); ``features(x)``
    the BCNN's. Both images go through the BCNN as one batch: the same weights,
    half the per-call overhead.
    """

    def __init__(self, base: nn.Module, top: nn.Module | None):
        super().__init__()
        self.base = base
        self.top = top

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x)

    def pair_features(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fa, fb = self.base(torch.cat([a, b], 0)).chunk(2)
        return fa, fb

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.top is None:
            raise RuntimeError("this siamese network has no top network (slowness training uses features only)")
        fa, fb = self.pair_features(a, b)
        return self.top(torch.cat([fa, fb], 1))


def he_init(net: nn.Module) -> nn.Module:
    """He (Kaiming) normal weights, zero biases, for every conv and linear layer.

    torch's default initialisation shrinks the signal at each layer; through
    CaffeNet's five convolutions (with LRN, no batch norm) and the TCNN's four
    layers the output and its gradients start near zero and Adam sits on the
    chance-level plateau for hundreds of iterations. The digit networks are
    shallow enough to keep torch's default.
    """
    heads = {id(m) for o in net.modules() if isinstance(o, OutputHeads) for m in o.heads.values()}
    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            if id(m) in heads:
                # Small output weights (as Caffe's 0.005-0.01 gaussians): a He-scaled
                # softmax starts far from uniform, and its large first gradients
                # silence a whole TCNN layer (observed: conv2 of the TCNN all zero).
                nn.init.normal_(m.weight, std=0.01)
            else:
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            nn.init.zeros_(m.bias)
    return net
