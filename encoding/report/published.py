"""The seed's published numbers, as data: Table 9.1 (Ch. 9, "Pixels to Voxels") and Table 2.1 (Ch. 2,
"Learning to See by Moving"). Printed beside ours, never read into a result.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PublishedRow:
    """One row of a published ROI table: a measure of one model, mean and sd per ROI (in %)."""

    measure: str
    model: str
    mean: tuple[float, ...]
    sd: tuple[float, ...]


#: The ROIs of the seed's Table 9.1 (ch. 9, "Pixels to Voxels"), in its order.
SEED_ROIS = ("V1", "V2", "V3", "V4", "LO", "OFA", "FFA", "EBA", "PPA")
#: The seed's Table 9.1, as printed: mean ± sd over 1000 bootstrap runs. Measures are named as our report
#: names them ("% Significant" -> "% significant", "% Variance" -> "% explained variance").
SEED_TABLE_9_1 = (
    PublishedRow("% significant", "ConvNet", (32.8, 24.6, 16.3, 17.7, 41.7, 67.3, 69.2, 60.1, 47.7),
                 (2.9, 1.9, 1.6, 1.6, 2.2, 4.3, 3.1, 3.4, 2.0)),
    PublishedRow("% significant", "Baseline", (32.6, 26.6, 13.9, 11.0, 32.4, 53.3, 65.0, 57.6, 47.7),
                 (2.9, 2.6, 1.9, 1.5, 1.9, 3.6, 3.5, 3.3, 2.6)),
    PublishedRow("% explained variance", "ConvNet", (8.1, 6.4, 4.5, 4.7, 10.8, 17.4, 19.7, 15.5, 14.8),
                 (0.6, 0.4, 0.3, 0.3, 0.8, 2.0, 2.2, 1.6, 1.3)),
    PublishedRow("% explained variance", "Baseline", (7.5, 6.4, 4.0, 3.5, 8.4, 13.8, 17.8, 14.6, 14.2),
                 (0.6, 0.5, 0.3, 0.2, 0.6, 1.3, 1.7, 1.4, 1.4)),
)
#: Where the seed finds the ConvNet ahead of the Baseline ("intermediate visual ROIs"); about equal elsewhere.
AHEAD_ROIS = ("V4", "LO", "OFA")

#: The seed's Table 2.1, MNIST test error (%) by method and label budget.
SEED_DIGIT_ERRORS: dict[str, dict[int, float]] = {
    "scratch": {100: 20.1, 300: 8.3, 1000: 4.5, 10000: 1.6},
    "sfa_m10": {100: 11.2, 300: 6.4, 1000: 3.5, 10000: 2.1},
    "sfa_m100": {100: 11.9, 300: 6.4, 1000: 4.8, 10000: 4.7},
    "egomotion": {100: 8.7, 300: 3.6, 1000: 2.0, 10000: 0.9},
}
SEED_NOTE = "seed's numbers: thesis Table 2.1 (Agrawal et al. 2015), 5M pretraining pairs, SGD, mean of 3 runs"
