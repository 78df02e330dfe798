"""Category-indicator features (the 19-Cat baseline) from a study's categories.tsv."""
from __future__ import annotations

import numpy as np
import pytest

from encoding.base.errors import InputError
from encoding.study import Categories, Study, load_study, save_study
from features.categories import CategoryFeatures, category_features, labels_to_features


def _tiny_study(categories: Categories | None, n_train=6, n_test=3, n_voxels=4) -> Study:
    rng = np.random.default_rng(0)
    return Study(
        name="tiny",
        subject="S1",
        rois=["V1"],
        stimuli_train=rng.integers(0, 256, (n_train, 8, 8, 3), dtype=np.uint8),
        stimuli_test=rng.integers(0, 256, (n_test, 8, 8, 3), dtype=np.uint8),
        responses_train=rng.standard_normal((2, n_train, n_voxels)).astype(np.float32),
        responses_test=rng.standard_normal((3, n_test, n_voxels)).astype(np.float32),
        voxels={
            "voxel": np.arange(n_voxels),
            "roi": np.array(["V1"] * n_voxels, dtype=object),
            "x": np.zeros(n_voxels),
            "y": np.zeros(n_voxels),
        },
        categories=categories,
    )


def test_round_trip_through_a_saved_study(tmp_path):
    rng = np.random.default_rng(1)
    train = rng.integers(0, 2, (6, 3), dtype=np.uint8)
    test = rng.integers(0, 2, (3, 3), dtype=np.uint8)
    names = ["face", "body", "building"]
    save_study(_tiny_study(Categories(names=names, train=train, test=test)), tmp_path / "S")
    result = category_features(load_study(tmp_path / "S"))
    assert isinstance(result, CategoryFeatures)
    assert result.names == tuple(names)
    assert result.features.dtype == np.float32 and result.features.shape == (9, 3)
    # training rows first, then test rows, each in the study's order
    np.testing.assert_array_equal(result.features[:6], train)
    np.testing.assert_array_equal(result.features[6:], test)


def test_study_without_categories_is_an_input_error(tmp_path):
    save_study(_tiny_study(None), tmp_path / "S")
    with pytest.raises(InputError, match="categories.tsv"):
        category_features(load_study(tmp_path / "S"))


def test_labels_to_features():
    labels = np.array([[0, 1], [1, 1], [0, 0]], dtype=np.uint8)
    features = labels_to_features(labels)
    assert features.dtype == np.float32
    np.testing.assert_array_equal(features, labels.astype(float))
    np.testing.assert_array_equal(labels_to_features([[True, False]]), [[1.0, 0.0]])
    with pytest.raises(InputError):
        labels_to_features(np.array([0, 1, 1]))  # not 2-D
    with pytest.raises(InputError):
        labels_to_features(np.array([[0, 2]]))  # not 0/1


def test_embedded_stimulus_labels_become_features():
    from features.stimuli import CATEGORY_NAMES, generate_stimuli

    stimuli = generate_stimuli(4, size=32, seed=0)
    features = labels_to_features(stimuli.labels)
    assert features.shape == (4, len(CATEGORY_NAMES))
    np.testing.assert_array_equal(features, stimuli.labels)
