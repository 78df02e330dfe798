"""Voxel tuning: exact top-k against a closed-form ridge, category tuning, resume, flat memory."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler

from encoding.base.errors import InputError
from encoding.study import Categories, Study, save_study
from encoding.model.extremes import Extremes, update_extremes
from p2v.tuning import run_tuning
from features.collections import NpyCollection

SIZE = 32
# A tiny ConvNet space: squeezenet's first ReLU at a 32-pixel input (64 x 15 x 15 features).
NET = dict(model="squeezenet1_1", layers=["relu1=features.1"], input_size=SIZE)
ROIS = ["V1", "V2", "FFA", "PPA"]


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on a shared, oversubscribed machine two threads spin-wait 10x slower on these tiny batches."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A small study (embedded stimuli) with a water voxel, a face voxel, a ConvNet voxel and a noise voxel, fitted."""
    from features.convnet import load_convnet
    from features.extract import ConvNetSource, extract_images, extract_study
    from features.stimuli import generate_stimuli

    from p2v.fit.pipeline import fit_study

    root = tmp_path_factory.mktemp("tuning")
    n_train, n_test = 160, 40
    stim = generate_stimuli(n_train + n_test, size=SIZE, seed=11)
    names = list(stim.names)
    study = Study(
        name="tuning-test", subject="", rois=ROIS,
        stimuli_train=stim.images[:n_train], stimuli_test=stim.images[n_train:],
        responses_train=np.zeros((2, n_train, 4), np.float32), responses_test=np.zeros((3, n_test, 4), np.float32),
        voxels={"voxel": np.arange(4), "roi": np.array(["V1", "V2", "FFA", "PPA"], dtype=object),
                "x": np.arange(4.0), "y": np.zeros(4)},
        categories=Categories(names, stim.labels[:n_train], stim.labels[n_train:]),
    )
    net = load_convnet(NET["model"], "random", 0, NET["layers"], input_size=NET["input_size"])
    store = extract_images((study.stimuli_train, study.stimuli_test), ConvNetSource(net), root / "F_net")
    extract_study(study, "categories", root / "F_cat")  # responses are made next, from the features
    conv = np.asarray(store.load("relu1"), dtype=np.float64)
    rng = np.random.default_rng(0)
    drive = (conv - conv.mean(0)) / (conv.std(0) + 1e-9) @ rng.standard_normal(conv.shape[1])
    drive /= drive.std()
    labels = stim.labels.astype(float)
    signals = np.stack([drive, np.zeros(len(drive)), 3 * labels[:, names.index("face")],
                        3 * labels[:, names.index("water")]], axis=1)
    noise = lambda reps: 0.4 * rng.standard_normal((reps,) + signals.shape)  # noqa: E731
    study.responses_train = (signals[None, :n_train] + noise(2)[:, :n_train]).astype(np.float32)
    study.responses_test = (signals[None, n_train:] + noise(3)[:, n_train:]).astype(np.float32)
    study.responses_train[:, :, 1] = rng.standard_normal((2, n_train))  # V2: pure noise, never significant
    study.responses_test[:, :, 1] = rng.standard_normal((3, n_test))
    save_study(study, root / "S")
    fit_study(root / "S", [root / "F_net", root / "F_cat"], root / "FIT", verbose=False)
    fit = read_rows(root / "FIT" / "voxels.tsv")
    assert [r["best_space"] for r in fit] == ["relu1", fit[1]["best_space"], "categories", "categories"]
    assert [r["significant"] == "true" for r in fit] == [True, False, True, True]
    np.save(root / "train_images.npy", study.stimuli_train)
    return dict(root=root, study=study, store=store, names=names, n_train=n_train,
                fit=fit, alpha=json.loads((root / "FIT" / "fit.json").read_text())["alphas"]["relu1"])


def test_extremes_keep_the_k_largest_and_smallest():
    rng = np.random.default_rng(0)
    values = rng.standard_normal((50, 3))
    values[7, 0] = values[3, 0]  # a tie: the lower image index goes first
    state = Extremes.empty(3, 4)
    for start in range(0, 50, 16):
        state = update_extremes(state, values[start : start + 16], np.arange(start, min(start + 16, 50)))
    for v in range(3):
        order = np.lexsort((np.arange(50), -values[:, v]))
        np.testing.assert_array_equal(state.top_index[v], order[:4])
        np.testing.assert_array_equal(state.bottom_index[v], np.lexsort((np.arange(50), values[:, v]))[:4])
        np.testing.assert_array_equal(state.top_values[v], values[order[:4], v])


def test_top_images_match_closed_form_ridge(fitted, tmp_path):
    """Streaming the study's own images must rank them as sklearn's ridge on the stored features does."""
    expected = closed_form_predictions(fitted)
    result = run_tuning(fitted["root"] / "FIT", tmp_path / "T", collection=fitted["root"] / "train_images.npy",
                        voxels=[0], k=5, batch_size=48)
    np.testing.assert_array_equal(result.top_index[0], np.argsort(-expected)[:5])
    np.testing.assert_array_equal(result.bottom_index[0], np.argsort(expected)[:5])
    # Neither is a derived bound. The stream is float32 (features re-extracted, z-scored, clipped, the float32
    # refit's weights) against sklearn in float64; at alpha = 1 with p = 14,400 features on n = 160 images the
    # solve's worst-case amplification of float32 rounding (conditioning (1 + rho) x (3 sqrt(m) + 4) u, as in
    # test_ridge) exceeds 1. A wrong ranking, clip or z-scoring errs by far more than 1e-4.
    np.testing.assert_allclose(result.top_predicted[0], np.sort(expected)[::-1][:5], rtol=1e-4, atol=1e-4)
    # The refit repeats the fit's float32 refit of this voxel at its alpha, but as a product of 1 column, not
    # 4 (matrix-vector and matrix-matrix kernels sum in different orders): equal only to rounding, unbounded
    # by the same conditioning; exact agreement would need the fit's batch (a source change).
    assert result.refit_test_r[0] == pytest.approx(float(fitted["fit"][0]["test_r"]), rel=0, abs=1e-5)
    rows = read_rows(tmp_path / "T" / "tuning.tsv")
    assert [int(r["image"]) for r in rows if r["which"] == "top"] == list(np.argsort(-expected)[:5])
    assert (tmp_path / "T" / "montage.png").stat().st_size > 10_000


def closed_form_predictions(fitted) -> np.ndarray:
    """The ConvNet voxel's ridge (sklearn, z-scored features, the fit's alpha) on the study's training images."""
    X = np.asarray(fitted["store"].load("relu1"), dtype=np.float64)
    n_train = fitted["n_train"]
    y = fitted["study"].responses_train[:, :, 0].mean(0)
    scaler = StandardScaler().fit(X[:n_train])
    ridge = Ridge(alpha=fitted["alpha"]).fit(scaler.transform(X[:n_train]), y)
    return ridge.predict(scaler.transform(X[:n_train]))


def test_killed_run_resumes_to_the_same_result(fitted, tmp_path, monkeypatch, capsys):
    collection = fitted["root"] / "train_images.npy"
    args = dict(collection=collection, voxels=[0], k=5, batch_size=32, chunk_size=64)
    expected = closed_form_predictions(fitted)
    real_batch = NpyCollection.batch

    def dying(self, start, stop):
        if start >= 96:
            raise KeyboardInterrupt
        return real_batch(self, start, stop)

    monkeypatch.setattr(NpyCollection, "batch", dying)
    with pytest.raises(KeyboardInterrupt):
        run_tuning(fitted["root"] / "FIT", tmp_path / "T", **args)
    assert not (tmp_path / "T").exists() and (tmp_path / ".T.tuning" / "state.npz").is_file()
    monkeypatch.setattr(NpyCollection, "batch", real_batch)
    capsys.readouterr()
    resumed = run_tuning(fitted["root"] / "FIT", tmp_path / "T", **args)
    assert "resuming the interrupted tuning run at image 64 of 160" in capsys.readouterr().out
    # the images before the kill count: same ranking as the closed form over all 160
    np.testing.assert_array_equal(resumed.top_index[0], np.argsort(-expected)[:5])
    np.testing.assert_array_equal(resumed.bottom_index[0], np.argsort(expected)[:5])
    assert json.loads((tmp_path / "T" / "tuning.json").read_text())["images_streamed_this_run"] == 160 - 64
    assert not (tmp_path / ".T.tuning").exists()


def test_category_voxels_prefer_their_category(fitted, tmp_path):
    """Default voxels (best per ROI) on the embedded collection: the water voxel's top images show water."""
    k = 8
    result = run_tuning(fitted["root"] / "FIT", tmp_path / "T", collection="embedded", n_images=480, k=k, seed=3)
    assert list(result.voxels) == [0, 2, 3]  # V1, FFA, PPA in study order; V2 has no significant voxel
    assert result.roi == ["V1", "FFA", "PPA"]
    rows = read_rows(tmp_path / "T" / "tuning.tsv")
    study_labels = np.concatenate([fitted["study"].categories.train, fitted["study"].categories.test])
    for voxel, category in ((3, "water"), (2, "face")):
        base_rate = study_labels[:, fitted["names"].index(category)].mean()
        top = [r["categories"].split(",") for r in rows if int(r["voxel"]) == voxel and r["which"] == "top"]
        bottom = [r["categories"].split(",") for r in rows if int(r["voxel"]) == voxel and r["which"] == "bottom"]
        share = np.mean([category in c for c in top])
        assert len(top) == k and share >= 0.75, (category, share, base_rate)
        if category == "water":  # rare (about 7% of images): far above its base rate
            assert share > 5 * base_rate, (share, base_rate)
        assert not any(category in c for c in bottom)
    summary = json.loads((tmp_path / "T" / "tuning.json").read_text())
    assert any("random" in note for note in summary["notes"])  # the untrained network is said so


def test_bad_input(fitted, tmp_path):
    fit = fitted["root"] / "FIT"
    with pytest.raises(InputError, match="voxel\\(s\\) 9 were not fitted"):
        run_tuning(fit, tmp_path / "T", voxels=[9])
    with pytest.raises(InputError, match="F_cat: space categories needs category labels"):
        run_tuning(fit, tmp_path / "T", collection=fitted["root"] / "train_images.npy", voxels=[3])
    (tmp_path / "T").mkdir()
    with pytest.raises(InputError, match="already exists"):
        run_tuning(fit, tmp_path / "T")


# Run in a fresh interpreter: the peak of one tuning run, from the RSS after the imports.
_PEAK_SCRIPT = """
import ctypes, json, sys
from pathlib import Path
import torch
from p2v.tuning import run_tuning

def kb(key):
    with open("/proc/self/status") as f:
        return [int(line.split()[1]) for line in f if line.startswith(key)][0]

try:  # glibc: fixed thresholds (see peak_in_fresh_process)
    libc = ctypes.CDLL(None)
    libc.mallopt(-3, 64 * 1024)  # M_MMAP_THRESHOLD: blocks of 64 KiB and more always mmapped, freed back at once
    libc.mallopt(-1, 128 * 1024)  # M_TRIM_THRESHOLD
except (OSError, AttributeError):
    pass
torch.set_num_threads(1)
fit, out, collection = map(Path, sys.argv[1:4])
start = kb("VmRSS:")
run_tuning(fit, out, collection=collection, voxels=[0], k=6, batch_size=64)
print(json.dumps([kb("VmHWM:"), start]))
"""


def peak_in_fresh_process(fit: Path, out: Path, collection: Path) -> tuple[int, int]:
    """(peak RSS, RSS after the imports) in kB of one tuning run in a new interpreter.

    Not a fork of pytest: after the notebooks and the other tuning tests, a
    forked child's peak moved by 3.7-6.5 MB between runs of the same work (what
    the parent had allocated and freed before), enough to fail a 10% bound on
    flat memory with nothing held. glibc's malloc also raises its mmap threshold
    each time a large block is freed, after which blocks of that size stay
    resident: the peak then depends on the order of frees, not on what the run
    holds (measured: 400 vs 4,000 images 1.01-1.10 apart with the default
    thresholds, within 0.1% with fixed ones).
    """
    done = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(fit), str(out), str(collection)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return tuple(json.loads(done.stdout.strip().splitlines()[-1]))


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_peak_memory_does_not_grow_with_the_collection(fitted, tmp_path):
    rng = np.random.default_rng(0)
    peaks = {}
    for n in (400, 4000):
        np.save(tmp_path / f"c{n}.npy", rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8))
        peaks[n] = peak_in_fresh_process(fitted["root"] / "FIT", tmp_path / f"out{n}", tmp_path / f"c{n}.npy")
    assert json.loads((tmp_path / "out4000" / "tuning.json").read_text())["n_images"] == 4000
    growth = {n: peak - start for n, (peak, start) in peaks.items()}  # kB above the RSS after the imports
    # The bound is on the difference, not a ratio: 10% of the ~240 MB run (model, store, one
    # batch) is more than all 10.5 MB of the 3,600 extra images. Holding a quarter of them
    # (2.6 MB) fails it; the run itself measured 8 kB apart at the two sizes.
    extra_images_kb = (4000 - 400) * SIZE * SIZE * 3 / 1024
    assert growth[4000] - growth[400] <= 0.25 * extra_images_kb, (peaks, growth)
