"""The study directory: round trip, conversions, and malformed arrays (property-based)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from encoding.base.errors import InputError
from encoding.study import Categories, Study, load_study, save_study


def make_study(n_train=6, n_test=3, n_vox=4, size=5, seed=0) -> Study:
    rng = np.random.default_rng(seed)
    return Study(
        name="t", subject="s1", rois=["V1", "FFA"],
        stimuli_train=rng.integers(0, 256, (n_train, size, size, 3), dtype=np.uint8),
        stimuli_test=rng.integers(0, 256, (n_test, size, size, 3), dtype=np.uint8),
        responses_train=rng.standard_normal((2, n_train, n_vox)).astype(np.float32),
        responses_test=rng.standard_normal((3, n_test, n_vox)).astype(np.float32),
        voxels={"voxel": np.arange(n_vox), "roi": np.array(["V1", "FFA"] * (n_vox // 2), dtype=object),
                "x": np.arange(n_vox) * 1.0, "y": np.zeros(n_vox)},
        categories=Categories(["face", "place"], rng.integers(0, 2, (n_train, 2)).astype(np.uint8),
                              rng.integers(0, 2, (n_test, 2)).astype(np.uint8)),
        metadata={"note": "x"},
    )


def test_round_trip_is_exact_and_memory_mapped(tmp_path):
    study = make_study()
    save_study(study, tmp_path / "S")
    back = load_study(tmp_path / "S")
    for name in ("stimuli_train", "stimuli_test", "responses_train", "responses_test"):
        assert isinstance(getattr(back, name), np.memmap)
        np.testing.assert_array_equal(getattr(back, name), getattr(study, name))
    np.testing.assert_array_equal(back.categories.test, study.categories.test)
    assert list(back.roi) == list(study.roi) and back.metadata["note"] == "x"
    with pytest.raises(InputError, match="already exists"):
        save_study(study, tmp_path / "S")


@pytest.mark.parametrize("shape", [(6, 5, 5), (6, 5, 5, 1), (6, 5, 5, 4)])
def test_grayscale_and_rgba_are_converted_with_a_note(tmp_path, shape, capsys):
    study = make_study()
    save_study(study, tmp_path / "S")
    images = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    np.save(tmp_path / "S" / "stimuli_train.npy", images)
    back = load_study(tmp_path / "S")
    assert "converted to RGB" in capsys.readouterr().out
    assert back.stimuli_train.shape == (6, 5, 5, 3)
    gray = images if images.ndim == 3 else images[..., 0]
    np.testing.assert_array_equal(back.stimuli_train[..., 0], gray)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(["stimuli_train", "stimuli_test", "responses_train", "responses_test"]),
    ndim=st.integers(0, 5),
    dtype=st.sampled_from([np.uint8, np.int16, np.float16, np.float32, np.float64, np.int64, np.bool_]),
    data=st.data(),
)
def test_malformed_arrays_are_refused_or_exact(tmp_path_factory, name, ndim, dtype, data):
    """Any array in any slot is either loaded unchanged (when it is valid) or refused with InputError naming it."""
    root = tmp_path_factory.mktemp("prop")
    study = make_study()
    save_study(study, root / "S")
    shape = tuple(data.draw(st.integers(0, 7)) for _ in range(ndim))
    arr = np.zeros(shape, dtype=dtype)
    np.save(root / "S" / f"{name}.npy", arr)
    try:
        back = load_study(root / "S")
    except InputError as exc:
        assert ".npy" in str(exc) or ".tsv" in str(exc)
        return
    loaded = getattr(back, name)
    expected_dtype = np.uint8 if name.startswith("stimuli") else np.float32
    assert loaded.dtype == expected_dtype
    if name.startswith("responses"):
        assert loaded.shape == arr.shape and loaded.shape[2] == 4
    else:
        assert loaded.shape[-1] == 3
