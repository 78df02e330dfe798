"""features.extract and ``p2v extract``: study -> feature store, chunked, resumable, honest."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from p2v.cli import main
from encoding.base.errors import InputError
from encoding.study import Categories, Study, load_study, save_study
from features.convnet import load_convnet
from features.extract import ConvNetSource, compute_features, extract_arrays, extract_images, extract_study
from features.store import open_store, partial_path

ROOT = Path(__file__).resolve().parents[1]


def tiny_study(path: Path, n_train=4, n_test=2, size=64, seed=0, categories=True) -> Path:
    rng = np.random.default_rng(seed)
    n_vox = 5
    study = Study(
        name="tiny",
        subject="S1",
        rois=["V1"],
        stimuli_train=rng.integers(0, 256, (n_train, size, size, 3), dtype=np.uint8),
        stimuli_test=rng.integers(0, 256, (n_test, size, size, 3), dtype=np.uint8),
        responses_train=rng.standard_normal((2, n_train, n_vox)).astype(np.float32),
        responses_test=rng.standard_normal((3, n_test, n_vox)).astype(np.float32),
        voxels={"voxel": np.arange(n_vox), "roi": np.array(["V1"] * n_vox, dtype=object),
                "x": rng.random(n_vox), "y": rng.random(n_vox)},
        categories=Categories(
            names=["face", "place"],
            train=rng.integers(0, 2, (n_train, 2)).astype(np.uint8),
            test=rng.integers(0, 2, (n_test, 2)).astype(np.uint8),
        ) if categories else None,
    )
    return save_study(study, path)


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    return tiny_study(tmp_path_factory.mktemp("study") / "S")


@pytest.fixture(scope="module")
def alexnet():
    return load_convnet("alexnet", weights="random", seed=0)


@pytest.fixture(scope="module")
def exact_features(study_dir, alexnet) -> dict[str, np.ndarray]:
    """The fp32 extractor on all images, training first (what every store must hold)."""
    study = load_study(study_dir)
    images = np.concatenate([study.stimuli_train, study.stimuli_test])
    return {k: v.numpy() for k, v in alexnet(images).items()}


def test_extract_study_writes_every_layer(study_dir, alexnet, exact_features, tmp_path, capsys):
    store = extract_study(study_dir, "alexnet", tmp_path / "F", weights="random", batch_size=4)
    out = capsys.readouterr().out
    assert "random (seed 0)" in out and "peak memory" in out and str(tmp_path / "F") in out
    assert store.spaces == ["conv1", "conv2", "conv3", "conv4", "conv5", "fc6", "fc7"]
    assert (store.n_train, store.n_test) == (4, 2)
    for k, values in exact_features.items():
        np.testing.assert_array_equal(store.load(k), values)  # batches of 4 (and 2) equal one batch of 6
        assert store.shape(k) == alexnet.layer_shapes[k] and int(np.prod(store.shape(k))) == values.shape[1]
    m = store.manifest
    study = load_study(study_dir)
    raw = hashlib.sha256(study.stimuli_train.tobytes() + study.stimuli_test.tobytes()).hexdigest()
    assert m["images_sha256"] == raw
    assert m["model"] == "alexnet" and m["weights"]["kind"] == "random" and m["weights"]["seed"] == 0
    assert m["preprocessing"]["input_size"] == [224, 224] and m["preprocessing"]["antialias"] is True
    assert m["dtype"] == "float32" and m["fast_path"] is None and m["complete"] is True
    assert m["spaces"]["conv1"]["shape"] == [64, 55, 55] and m["spaces"]["conv1"]["n_features"] == 64 * 55 * 55
    assert {"created", "versions", "format_version", "notes"} <= set(m)
    assert any("random" in note for note in m["notes"])


def test_fast_extraction_records_and_prints_agreement(study_dir, exact_features, tmp_path, capsys):
    store = extract_study(study_dir, "alexnet", tmp_path / "F", fast=True, dtype="float16", batch_size=3)
    printed = capsys.readouterr().out
    fast_path = store.manifest["fast_path"]
    assert "Pearson r" in printed and f"{fast_path['r']['fc7']:.6f}" in printed
    assert fast_path["used"] is True and list(fast_path["r"]) == store.spaces
    for k, values in exact_features.items():
        got = store.load(k)
        assert got.dtype == np.float16
        r = np.corrcoef(got.astype(np.float64).ravel(), values.ravel())[0, 1]
        assert fast_path["r"][k] >= 0.999 and r >= 0.999, (k, r)


def test_float16_store_is_the_rounded_fp32(study_dir, alexnet, exact_features, tmp_path):
    study = load_study(study_dir)
    store = extract_images((study.stimuli_train, study.stimuli_test), ConvNetSource(alexnet), tmp_path / "F", dtype="float16")
    for k in ("conv5", "fc7"):
        np.testing.assert_array_equal(store.load(k), exact_features[k].astype(np.float16))


def test_in_memory_and_streaming_helpers(study_dir, alexnet, exact_features):
    images = np.concatenate([load_study(study_dir).stimuli_train, load_study(study_dir).stimuli_test])
    small = compute_features(images, model="alexnet", layers=["conv2", "fc6"])
    assert list(small) == ["conv2", "fc6"]
    np.testing.assert_array_equal(small["fc6"], exact_features["fc6"])
    batches = list(extract_arrays(images, alexnet, batch_size=4))
    assert [len(b["conv1"]) for b in batches] == [4, 2]
    np.testing.assert_array_equal(np.concatenate([b["fc7"] for b in batches]), exact_features["fc7"])


def test_stale_store_is_refused_and_force_rebuilds(study_dir, alexnet, tmp_path, capsys):
    out = tmp_path / "F"
    study = load_study(study_dir)
    images = (study.stimuli_train, study.stimuli_test)
    seed0 = ConvNetSource(alexnet)
    extract_images(images, seed0, out, batch_size=4)
    before = (out / "conv1.npy").stat().st_mtime_ns
    extract_images(images, seed0, out, batch_size=4)
    assert "up to date" in capsys.readouterr().out and (out / "conv1.npy").stat().st_mtime_ns == before
    seed1 = ConvNetSource(load_convnet("alexnet", seed=1))
    with pytest.raises(InputError, match=r"F: was extracted with a different weights \(store: random, seed 0; now: random, seed 1\).*--force"):
        extract_images(images, seed1, out)
    other = load_study(tiny_study(tmp_path / "S2", seed=1))
    with pytest.raises(InputError, match="different images_sha256"):
        extract_images((other.stimuli_train, other.stimuli_test), seed0, out)
    with pytest.raises(InputError, match="different dtype"):
        extract_images(images, seed0, out, dtype="float16")
    old_conv1 = np.array(open_store(out).load("conv1"))
    rebuilt = extract_images(images, seed1, out, force=True)
    assert rebuilt.manifest["weights"]["seed"] == 1
    assert rebuilt.manifest["weights"]["state_dict_sha256"] == seed1.extractor.weights_info["state_dict_sha256"]
    assert not np.array_equal(rebuilt.load("conv1"), old_conv1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["F", "S2"]  # nothing left beside it


def test_categories_need_categories_tsv(tmp_path):
    plain = tiny_study(tmp_path / "S", categories=False)
    with pytest.raises(InputError, match="has no categories.tsv"):
        extract_study(plain, "categories", tmp_path / "F")
    assert not (tmp_path / "F").exists()


def test_categories_space(study_dir, tmp_path):
    from features.categories import category_features

    result = category_features(load_study(study_dir))
    names, values = result.names, result.features
    store = extract_study(study_dir, "categories", tmp_path / "F")
    assert store.spaces == ["categories"] and store.shape("categories") == (len(names),)
    np.testing.assert_array_equal(store.load("categories"), np.asarray(values, np.float32))


def test_gabor_space(study_dir, tmp_path):
    from features.gabor import GaborPyramid

    store = extract_study(study_dir, "gabor", tmp_path / "F")
    pyramid = GaborPyramid.from_preset("kay2008", image_size=64)
    assert store.spaces == ["gabor"] and store.shape("gabor") == (pyramid.n_channels,)
    study = load_study(study_dir)
    # The store's one batch of all six images: the same products, so the same bits
    # (a batch of other images rounds differently, by up to ~4e-6 relative on AVX2).
    images = np.concatenate([study.stimuli_train, study.stimuli_test])
    assert len(images) <= 32  # extract_study's default batch holds them all
    np.testing.assert_array_equal(store.load("gabor"), pyramid(images, progress=False).numpy())


CHILD = textwrap.dedent(
    """
    import sys, time
    from features.extract import extract_study
    study, out, kill_at, hold = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "hold"

    def on_checkpoint(rows):
        print("CHECKPOINT", rows, flush=True)
        if rows == kill_at:
            print("READY", flush=True)
        if rows > kill_at or (rows == kill_at and hold):
            time.sleep(120)  # wait here to be killed (so it never finishes first)

    extract_study(study, "alexnet", out, batch_size=2, checkpoint_seconds=0, on_checkpoint=on_checkpoint)
    print("FINISHED", flush=True)
    """
)


def run_until_killed(study: Path, out: Path, kill_at: int, hold: bool) -> str:
    """Run an extraction in a child process; SIGKILL it once ``kill_at`` images are checkpointed."""
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(study), str(out), str(kill_at), "hold" if hold else "go"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
    )
    lines = []
    for line in child.stdout:
        lines.append(line)
        if line.startswith("READY"):
            os.kill(child.pid, signal.SIGKILL)
            break
    child.wait(timeout=60)
    child.stdout.close()
    return "".join(lines)


def test_killed_extraction_resumes_byte_identical(tmp_path, capsys):
    study = tiny_study(tmp_path / "S", n_train=8, n_test=2)  # 5 chunks of 2 images
    out = tmp_path / "F"
    first = run_until_killed(study, out, kill_at=2, hold=True)  # killed while it waits after chunk 1
    assert "CHECKPOINT 2" in first and not out.exists()
    progress = json.loads((partial_path(out) / "manifest.json").read_text())
    assert progress["rows_done"] == 2 and progress["complete"] is False
    with pytest.raises(InputError, match="interrupted"):
        open_store(out)
    second = run_until_killed(study, out, kill_at=6, hold=False)  # killed while it works on chunk 4
    assert "resuming the interrupted extraction" in second and "at image 2 of 10" in second
    assert "CHECKPOINT 2\n" not in second  # it did not redo chunk 1
    assert "FINISHED" not in second and not out.exists()
    assert json.loads((partial_path(out) / "manifest.json").read_text())["rows_done"] in (6, 8)
    capsys.readouterr()
    resumed = extract_study(study, "alexnet", out, batch_size=2, checkpoint_seconds=0)  # the third run completes
    assert "resuming the interrupted extraction" in capsys.readouterr().out
    assert not partial_path(out).exists()
    reference = extract_study(study, "alexnet", tmp_path / "REF", batch_size=2)  # never interrupted
    for space in reference.spaces:
        assert (out / f"{space}.npy").read_bytes() == (reference.path / f"{space}.npy").read_bytes(), space
    volatile = {"created", "versions"}
    assert {k: v for k, v in resumed.manifest.items() if k not in volatile} == {
        k: v for k, v in reference.manifest.items() if k not in volatile
    }


MEMORY_CHILD = textwrap.dedent(
    """
    import json, resource, sys, tracemalloc
    import numpy as np
    from features.convnet import load_convnet
    from features.extract import ConvNetSource, extract_images
    out = sys.argv[1]
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (200, 64, 64, 3), dtype=np.uint8)
    source = ConvNetSource(load_convnet("alexnet", layers=["conv1"]))
    extract_images(images[:10], source, out + "/warm", batch_size=10)  # libraries, kernels, one batch
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    tracemalloc.start()
    store = extract_images(images, source, out + "/big", batch_size=10)
    traced = tracemalloc.get_traced_memory()[1]
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    conv1 = store.load("conv1")
    print(json.dumps({"rss_growth": after - before, "traced_peak": traced, "layer_bytes": conv1.nbytes,
                      "rows_written": int((conv1.max(axis=1) > 0).sum())}))
    """
)


def test_extraction_streams_in_chunks(tmp_path):
    """conv1 of 200 images is 155 MB; extracting it must never hold more than a few batches."""
    proc = subprocess.run(
        [sys.executable, "-c", MEMORY_CHILD, str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["layer_bytes"] == 200 * 64 * 55 * 55 * 4
    assert result["rows_written"] == 200
    assert result["rss_growth"] < result["layer_bytes"] / 8, result
    assert result["traced_peak"] < result["layer_bytes"] / 8, result


def test_cli_extract(study_dir, tmp_path, capsys):
    out = tmp_path / "F_alexnet"
    code = main(["extract", "--study", str(study_dir), "--model", "alexnet", "--weights", "random", "--out", str(out)])
    assert code == 0
    assert open_store(out).spaces == ["conv1", "conv2", "conv3", "conv4", "conv5", "fc6", "fc7"]
    capsys.readouterr()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    target = tmp_path / "F_bad"
    code = main(["extract", "--study", str(study_dir), "--model", "alexnet", "--weights", str(bad), "--out", str(target)])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.count("\n") == 1 and captured.err.startswith("p2v extract: error:") and "bad.pt" in captured.err
    assert not target.exists() and not partial_path(target).exists()


def test_extract_images_without_a_study(tmp_path, alexnet):
    """Tuning and the synthetic generator call the store on raw arrays (all training images)."""
    images = np.random.default_rng(3).integers(0, 256, (3, 32, 48, 3), dtype=np.uint8)
    source = ConvNetSource(alexnet)
    store = extract_images(images, source, tmp_path / "F")
    assert (store.n_train, store.n_test) == (3, 0)
    np.testing.assert_array_equal(store.load("conv1"), source.extractor(images)["conv1"].numpy())
    with pytest.raises(InputError, match="uint8"):
        extract_images(images.astype(np.float32), source, tmp_path / "G")
