"""pixels2voxels' encoding model: the fMRI side of the package as a library, one subpackage per job.

``study`` and ``fit`` are the study- and fit-directory formats; ``io`` brings data in (NIfTI, GIFTI,
surfaces, meshes); ``reliability`` is the stationarity filter; ``ridge`` the estimators; ``model`` picks
each voxel's best space; ``report`` makes the tables; ``viz`` draws; ``page`` writes the HTML report;
``stats`` holds the statistics; ``base`` the utilities every job leans on. The public API of each is its
``__all__``; everything else is free to move.

``from encoding import RidgeCV`` is lazy, so ``p2v --help`` and the light modules (study, fit, base) do
not load torch.
"""
from __future__ import annotations

from .base.errors import InputError
from .fit import FitDirectory, load_fit
from .study import Study, load_study, save_study

__all__ = ["BandedRidgeCV", "FitDirectory", "InputError", "RidgeCV", "Study", "load_fit", "load_study", "save_study"]


def __getattr__(name: str):
    if name == "RidgeCV":
        from .ridge import RidgeCV

        return RidgeCV
    if name == "BandedRidgeCV":
        from .ridge import BandedRidgeCV

        return BandedRidgeCV
    raise AttributeError(f"module 'encoding' has no attribute {name!r}")
