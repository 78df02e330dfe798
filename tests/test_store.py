"""features.store: layout, opening errors, staleness, resumable chunked writing (no network needed)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from encoding.base.errors import InputError
from features.store import (
    FINGERPRINT_FIELDS,
    FeatureStore,
    StoreWriter,
    check_existing,
    fingerprint,
    open_store,
    partial_path,
)

SPACES = {"conv": (2, 3, 4), "fc": (5,)}


def manifest(**changes) -> dict:
    base = {
        "model": "toy",
        "layers": list(SPACES),
        "nodes": {"conv": "a.1", "fc": "b.2"},
        "weights": {"kind": "random", "seed": 0, "state_dict_sha256": "aa"},
        "preprocessing": {"input_size": [8, 8]},
        "images_sha256": "bb",
        "n_train": 7,
        "n_test": 3,
        "dtype": "float32",
        "fast": False,
        "spaces": {k: {"shape": list(v)} for k, v in SPACES.items()},
    }
    base.update(changes)
    return base


def truth(n: int = 10) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {k: rng.standard_normal((n, int(np.prod(s)))).astype(np.float32) for k, s in SPACES.items()}


def write(out, m=None, stop_after=None, batch_size=3, log=None, checkpoint_seconds=0, **kw):
    """Write truth() through a StoreWriter; stop (as if killed) after ``stop_after`` chunks."""
    data = truth()
    writer = StoreWriter(
        out, m or manifest(), batch_size, checkpoint_seconds=checkpoint_seconds, log=log or (lambda s: None), **kw
    )
    for k, (start, stop) in enumerate(writer.chunks()):
        if stop_after is not None and k == stop_after:
            return writer
        for name, window in writer.window(start, stop).items():
            window[:] = data[name][start:stop]
        writer.commit(stop)
    return writer.finish(fast_path=None)


def test_round_trip_layout(tmp_path):
    store = write(tmp_path / "F")
    assert isinstance(store, FeatureStore) and store.path == tmp_path / "F"
    assert sorted(p.name for p in store.path.iterdir()) == ["conv.npy", "fc.npy", "manifest.json"]
    assert not partial_path(store.path).exists()
    assert store.spaces == ["conv", "fc"] and (store.n_train, store.n_test) == (7, 3)
    assert store.shape("conv") == (2, 3, 4) and store.shape("fc") == (5,)
    for name, values in truth().items():
        loaded = store.load(name)
        assert isinstance(loaded, np.memmap) and loaded.dtype == np.float32
        np.testing.assert_array_equal(loaded, values)
        np.testing.assert_array_equal(np.load(store.path / f"{name}.npy"), values)  # plain .npy files
    m = json.loads((store.path / "manifest.json").read_text())
    assert m["complete"] is True and m["rows_done"] == 10 and m["format_version"] == 1
    assert m["spaces"]["conv"] == {"shape": [2, 3, 4], "file": "conv.npy", "n_features": 24}


def test_float16_store(tmp_path):
    store = write(tmp_path / "F", manifest(dtype="float16"))
    assert store.load("fc").dtype == np.float16
    np.testing.assert_array_equal(store.load("fc"), truth()["fc"].astype(np.float16))  # one rounding, as astype's


def test_open_store_errors(tmp_path):
    with pytest.raises(InputError, match="nowhere: feature store does not exist"):
        open_store(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="manifest.json is missing"):
        open_store(tmp_path / "empty")
    write(tmp_path / "F", stop_after=2)
    with pytest.raises(InputError, match="an extraction was interrupted.*resume"):
        open_store(tmp_path / "F")
    shutil.copytree(partial_path(tmp_path / "F"), tmp_path / "copied")
    with pytest.raises(InputError, match="incomplete.*6 of 10 images"):
        open_store(tmp_path / "copied")
    store = write(tmp_path / "G")
    (store.path / "fc.npy").unlink()
    with pytest.raises(InputError, match="fc.npy: file is missing"):
        open_store(store.path)


def test_resume_continues_where_it_stopped(tmp_path):
    messages = []
    write(tmp_path / "F", stop_after=2, log=messages.append)  # killed after 2 chunks of 3
    assert json.loads((partial_path(tmp_path / "F") / "manifest.json").read_text())["rows_done"] == 6
    done_rows = []
    resumed = StoreWriter(tmp_path / "F", manifest(), batch_size=4, checkpoint_seconds=0, log=messages.append)
    assert resumed.rows_done == 6 and resumed.batch_size == 3  # the batch size it started with
    assert resumed.chunks() == [(6, 9), (9, 10)]
    data = truth()
    for start, stop in resumed.chunks():
        for name, window in resumed.window(start, stop).items():
            window[:] = data[name][start:stop]
        resumed.commit(stop)
        done_rows.append(resumed.rows_done)
    store = resumed.finish()
    assert done_rows == [9, 10] and any("resuming" in m for m in messages)
    uninterrupted = write(tmp_path / "G")
    for name in SPACES:
        assert (store.path / f"{name}.npy").read_bytes() == (uninterrupted.path / f"{name}.npy").read_bytes()


def test_background_checkpoints(tmp_path):
    recorded = []
    writer = write(tmp_path / "F", batch_size=1, stop_after=8, checkpoint_seconds=1e-9, on_checkpoint=recorded.append)
    writer._collect(wait=True)  # a background flush may still run when the process is killed
    progress = json.loads((partial_path(tmp_path / "F") / "manifest.json").read_text())
    assert recorded and recorded == sorted(recorded) and set(recorded) <= set(range(1, 9))
    assert progress["rows_done"] == recorded[-1] <= 8
    resumed = write(tmp_path / "F", batch_size=1, checkpoint_seconds=1e-9)
    for name, values in truth().items():
        np.testing.assert_array_equal(resumed.load(name), values)


def test_partial_with_other_fingerprint_is_discarded(tmp_path):
    write(tmp_path / "F", stop_after=1)
    messages = []
    other = manifest(weights={"kind": "random", "seed": 1, "state_dict_sha256": "cc"})
    writer = StoreWriter(tmp_path / "F", other, 3, log=messages.append)
    assert writer.rows_done == 0
    assert len(messages) == 1 and "discarding" in messages[0] and "weights (store: random, seed 0; now: random, seed 1)" in messages[0]


def test_chunks_must_continue_in_order(tmp_path):
    writer = StoreWriter(tmp_path / "F", manifest(), 3, log=lambda s: None)
    with pytest.raises(ValueError, match="does not continue"):
        writer.window(3, 6)
    with pytest.raises(ValueError, match="only 0 of 10"):
        writer.finish()


@pytest.mark.parametrize(
    "field, value",
    [
        ("weights", {"kind": "random", "seed": 1, "state_dict_sha256": "cc"}),
        ("images_sha256", "other"),
        ("dtype", "float16"),
        ("layers", ["conv"]),
        ("fast", True),
    ],
)
def test_stale_store_is_refused_naming_the_field(tmp_path, field, value):
    store = write(tmp_path / "F")
    assert check_existing(store.path, fingerprint(manifest())).path == store.path  # up to date
    wanted = fingerprint(manifest(**{field: value}))
    with pytest.raises(InputError, match=f"F: was extracted with a different {field} .*--force"):
        check_existing(store.path, wanted)
    assert check_existing(store.path, wanted, force=True) is None  # rebuild
    assert check_existing(store.path, fingerprint(manifest()), force=True) is None  # --force always rebuilds
    assert set(FINGERPRINT_FIELDS) >= {"model", "weights", "preprocessing", "images_sha256", "dtype", "layers"}


def test_weights_compare_by_tensors_not_by_where_the_file_is(tmp_path):
    file_weights = {"kind": "file", "path": "/a/w.pt", "file_sha256": "f", "state_dict_sha256": "s"}
    store = write(tmp_path / "F", manifest(weights=file_weights))
    moved = fingerprint(manifest(weights={**file_weights, "path": "/b/w.pt"}))
    assert check_existing(store.path, moved) is not None


def test_force_replaces_an_existing_store(tmp_path):
    write(tmp_path / "F")
    (tmp_path / "not_a_store").mkdir()
    with pytest.raises(InputError, match="not a feature store"):
        check_existing(tmp_path / "not_a_store", fingerprint(manifest()))
    store = write(tmp_path / "F", manifest(images_sha256="new"))
    assert store.manifest["images_sha256"] == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["F", "not_a_store"]  # nothing left beside it
