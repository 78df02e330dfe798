"""How well a voxel's responses repeat (the stationarity filter): SNR, p_SNR, the noise ceiling, and
which presentations p_SNR is computed from; streamed a block of voxels at a time.
"""
from __future__ import annotations

from .measures import explainable_variance, noise_ceiling_r, p_snr, Reliability, reliability, snr
from .p_snr_sources import p_snr_from, snr_from

__all__ = [
    "explainable_variance",
    "noise_ceiling_r",
    "p_snr",
    "p_snr_from",
    "Reliability",
    "reliability",
    "snr",
    "snr_from",
]
