"""Category-indicator features: the "19-Cat" baseline.

One 0/1 column per category, saying whether the category is visible in the
image (Naselaris et al. 2009 style semantic baseline, as used by "Pixels to
Voxels"). The labels come with the study (``categories.tsv``) or, for an
embedded collection, from :mod:`features.stimuli`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from encoding.base.errors import InputError

if TYPE_CHECKING:
    from encoding.study import Study


@dataclass
class CategoryFeatures:
    """Indicator features of every image of a study, training images first."""

    names: tuple[str, ...]
    features: np.ndarray  # float32 (N_train + N_test, C)


def labels_to_features(labels) -> np.ndarray:
    """0/1 labels (N, C) as a float32 feature matrix.

    Raises :class:`InputError` for anything that is not a 2-D array of 0s and 1s.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"category labels must be 2-D (images, categories), got shape {labels.shape}")
    if not np.isin(labels, (0, 1)).all():
        raise InputError("category labels must be 0 or 1")
    return labels.astype(np.float32)


def category_features(study: "Study") -> CategoryFeatures:
    """The category-indicator features of ``study``, from its ``categories.tsv``.

    Rows are the training images then the test images, in the study's order
    (the feature-store layout).
    """
    if study.categories is None:
        where = study.path / "categories.tsv" if study.path is not None else None
        raise InputError("the study has no categories.tsv, so there is no category model", where)
    c = study.categories
    features = labels_to_features(np.concatenate([np.asarray(c.train), np.asarray(c.test)]))
    return CategoryFeatures(names=tuple(c.names), features=features)
