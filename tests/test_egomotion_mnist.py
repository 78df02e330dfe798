"""IDX reading (gzipped or not), the scikit-learn fallback and the label subsets."""
import gzip
import struct

import numpy as np
import pytest

from encoding.base.errors import InputError
from features.egomotion.digits_evaluate import balanced_order
from features.egomotion.digits_data import allowed_budgets, load_digit_data, load_mnist_idx, read_idx, sklearn_digits


def _idx_bytes(array: np.ndarray) -> bytes:
    code = {np.dtype(np.uint8): 0x08, np.dtype(">i4"): 0x0C}[array.dtype]
    header = bytes([0, 0, code, array.ndim]) + b"".join(struct.pack(">i", d) for d in array.shape)
    return header + array.tobytes()


def _write_mnist(folder, n_train=30, n_test=12, gz=True, seed=0):
    rng = np.random.default_rng(seed)
    arrays = {
        "train-images-idx3-ubyte": rng.integers(0, 256, (n_train, 28, 28), dtype=np.uint8),
        "train-labels-idx1-ubyte": rng.integers(0, 10, n_train).astype(np.uint8),
        "t10k-images-idx3-ubyte": rng.integers(0, 256, (n_test, 28, 28), dtype=np.uint8),
        "t10k-labels-idx1-ubyte": rng.integers(0, 10, n_test).astype(np.uint8),
    }
    for name, arr in arrays.items():
        raw = _idx_bytes(arr)
        (folder / (name + (".gz" if gz else ""))).write_bytes(gzip.compress(raw) if gz else raw)
    return arrays


@pytest.mark.parametrize("gz", [True, False])
def test_mnist_idx_round_trip(tmp_path, gz):
    arrays = _write_mnist(tmp_path, gz=gz)
    data = load_mnist_idx(tmp_path)
    np.testing.assert_array_equal(data.train_images, arrays["train-images-idx3-ubyte"])
    np.testing.assert_array_equal(data.test_labels, arrays["t10k-labels-idx1-ubyte"])
    assert data.source == "mnist-idx" and data.is_mnist
    assert load_digit_data(tmp_path).train_images.shape == (30, 28, 28)


def test_idx_other_dtype_and_errors(tmp_path):
    arr = np.arange(24, dtype=">i4").reshape(2, 3, 4)
    (tmp_path / "x.idx").write_bytes(_idx_bytes(arr))
    np.testing.assert_array_equal(read_idx(tmp_path / "x.idx"), np.arange(24).reshape(2, 3, 4))
    (tmp_path / "bad").write_bytes(b"\x01\x02\x03\x04")
    with pytest.raises(InputError, match="magic"):
        read_idx(tmp_path / "bad")
    (tmp_path / "short").write_bytes(_idx_bytes(arr)[:-5])
    with pytest.raises(InputError, match="bytes"):
        read_idx(tmp_path / "short")
    with pytest.raises(InputError, match="t10k-images"):
        (tmp_path / "m").mkdir()
        _write_mnist(tmp_path / "m")
        (tmp_path / "m" / "t10k-images-idx3-ubyte.gz").unlink()
        load_digit_data(tmp_path / "m")


def test_sklearn_fallback_is_labelled_as_such():
    data = sklearn_digits()
    assert data.source == "sklearn-digits" and not data.is_mnist and "FALLBACK" in data.note
    assert data.train_images.shape == (1297, 28, 28) and data.test_images.shape == (500, 28, 28)
    assert data.train_images.dtype == np.uint8
    assert data.train_images[:, :4].max() == 0 and data.train_images[:, :, 24:].max() == 0  # MNIST-like border
    assert set(np.unique(data.test_labels)) == set(range(10))
    assert allowed_budgets(data, [100, 300, 1000, 10000]) == ([100, 300, 1000], [10000])
    assert load_digit_data(None).source == "sklearn-digits"


def test_balanced_nested_label_subsets():
    labels = np.repeat(np.arange(10), [50, 60, 70, 80, 90, 100, 110, 120, 130, 140])
    order = balanced_order(labels, seed=0)
    assert sorted(order.tolist()) == list(range(len(labels)))
    for n in (100, 300):
        counts = np.bincount(labels[order[:n]], minlength=10)
        assert counts.max() - counts.min() <= 1 and counts.sum() == n
    assert not np.array_equal(order[:100], balanced_order(labels, seed=1)[:100])
