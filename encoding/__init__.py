"""pixels2voxels' encoding model: study format, reliability, ridge, statistics, reports.

``from encoding import RidgeCV`` works as before; the import is lazy so that
``p2v --help`` and the light modules (study, tsv, errors) do not load torch.
"""
from __future__ import annotations

__all__ = ["BandedRidgeCV", "RidgeCV"]


def __getattr__(name: str):
    if name == "RidgeCV":
        from .ridge import RidgeCV

        return RidgeCV
    if name == "BandedRidgeCV":
        from .ridge import BandedRidgeCV

        return BandedRidgeCV
    raise AttributeError(f"module 'encoding' has no attribute {name!r}")
