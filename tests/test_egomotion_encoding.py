"""Motion-trained features in the encoding model (issue 15, item 7).

An egomotion CaffeNet (``p2v egomotion pretrain --data natural`` for two iterations) goes through ``p2v
extract --weights FILE`` like any weights file: its features equal a plain forward pass of CaffeNet loaded
with the file, and the store records the file and what its sidecar says (fc6-fc8 untrained). Beside
seeded random weights it gives one ``p2v report`` with a row per weight set (bench/egomotion_encoding.py);
ImageNet joins only where its file is cached. A file that does not fit is one line, and nothing is written.
"""
from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from encoding.base.errors import InputError
from p2v.cli import main as p2v
from encoding.fit import load_fit
from features.caffenet import CaffeNet, caffenet_trunk
from features.store import open_store
from features.weights import file_sha256, imagenet_file, read_sidecar

ROOT = Path(__file__).resolve().parents[1]
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def plain_input(images: np.ndarray, size: int = 227) -> torch.Tensor:
    """The preprocessing contract written out (as tests/test_convnet.py): whole image, antialiased bilinear."""
    x = torch.from_numpy(np.array(images)).permute(0, 3, 1, 2)  # a copy: the study's stimuli are read-only maps
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return ((x.float() / 255 - MEAN) / STD).contiguous()


def script():
    """bench/egomotion_encoding.py as a module."""
    spec = importlib.util.spec_from_file_location("egomotion_encoding", ROOT / "bench" / "egomotion_encoding.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def egomotion_file(tmp_path_factory) -> Path:
    """P/egomotion/caffenet.pt of a two-iteration natural-image pretraining, with its sidecar caffenet.json."""
    from p2v.egomotion.cli import main

    pre = tmp_path_factory.mktemp("egomotion") / "P"
    assert main(["pretrain", "--data", "natural", "--iterations", "2", "--batch-size", "2", "--crop-size", "67",
                 "--n-images", "12", "--image-size", "96", "--heldout-pairs", "8", "--budget", "quick", "--quiet",
                 "--seed", "0", "--out", str(pre)]) == 0
    return pre / "egomotion" / "caffenet.pt"


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """A study smaller than the tiny preset: 48 x 2 training and 16 x 4 test images, 8 voxels per ROI."""
    from p2v.simulate import simulate_design
    from synthetic_fmri.generator import Design

    design = Design(n_train=48, n_test=16, repeats_train=2, repeats_test=4, voxels_per_roi=8, image_size=32,
                    snr_range=(1.0, 3.0))
    return simulate_design(design, seed=0, out=tmp_path_factory.mktemp("study") / "S", name="mini")


@pytest.fixture(scope="module")
def egomotion_store(tmp_path_factory, study, egomotion_file) -> Path:
    out = tmp_path_factory.mktemp("features") / "F_egomotion"
    # batches of 16: the rows compared below come from a batch of exactly the images of the reference
    assert p2v(["extract", "--study", str(study), "--model", "caffenet", "--weights", str(egomotion_file),
                "--layers", "conv3,fc6", "--batch-size", "16", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def comparison(tmp_path_factory, study, egomotion_file) -> Path:
    """bench/egomotion_encoding.py on the study: Egomotion and Random; no ImageNet in an empty hub cache."""
    out = tmp_path_factory.mktemp("comparison") / "DIR"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCH_HOME", str(out.parent / "empty_torch_home"))
        assert script().main(["--weights", str(egomotion_file), "--study", str(study), "--layers", "conv3,fc6",
                              "--n-bootstrap", "50", "--out", str(out)]) == 0
    return out


def test_features_equal_a_plain_forward_pass_of_the_file(study, egomotion_file, egomotion_store):
    from encoding.study import load_study

    s = load_study(study)
    net = CaffeNet().eval()
    net.load_state_dict(torch.load(egomotion_file, weights_only=True))
    store = open_store(egomotion_store)
    assert s.n_train % 16 == 0 and s.n_test == 16  # the first training batch, and the test images' one batch
    for rows, images in ((slice(0, 16), s.stimuli_train[:16]), (slice(s.n_train, None), s.stimuli_test)):
        x = plain_input(images)
        with torch.no_grad():
            conv3 = net.features[:10](x)  # conv1 ... relu3
            fc6 = net.classifier[:2](torch.flatten(net.features(x), 1))  # fc6, relu6
        # the same modules on the same float32 batch: the same kernels, bit for bit (tests/test_convnet.py)
        np.testing.assert_array_equal(store.load("conv3")[rows], conv3.reshape(16, -1).numpy())
        np.testing.assert_array_equal(store.load("fc6")[rows], fc6.numpy())
    assert not torch.equal(caffenet_trunk().conv3.weight, net.features.conv3.weight)  # the file's, not an init


def test_the_manifest_records_the_file_and_its_sidecar(egomotion_file, egomotion_store, capsys):
    manifest = open_store(egomotion_store).manifest
    weights = manifest["weights"]
    assert weights["kind"] == "file" and weights["path"] == str(egomotion_file.resolve())
    assert weights["file_sha256"] == file_sha256(egomotion_file)
    sidecar = weights["sidecar"]
    assert sidecar["path"] == str(egomotion_file.with_suffix(".json").resolve())
    assert sidecar["content"] == json.loads(egomotion_file.with_suffix(".json").read_text())
    assert sidecar["content"]["trained_layers"] == ["conv1", "conv2", "conv3", "conv4", "conv5"]
    assert sidecar["content"]["untrained_layers"] == ["fc6", "fc7", "fc8"]
    notes = [n for n in manifest["notes"] if "sidecar" in n]
    assert len(notes) == 1
    assert "trained: features (conv1-conv5)" in notes[0] and "untrained: classifier (fc6, fc7, fc8)" in notes[0]
    assert notes[0].endswith("(so fc6 here are features of untrained, random weights)")  # conv3 is trained


def test_a_sidecar_names_its_weights_file(tmp_path):
    weights = tmp_path / "net.pt"
    weights.write_bytes(b"")
    assert read_sidecar(weights) is None
    (tmp_path / "net.json").write_text(json.dumps({"weights": "other.pt", "trained": "all"}))
    assert read_sidecar(weights) is None  # a JSON of the same stem about another file is not its sidecar
    (tmp_path / "net.json").write_text("{not json")
    assert read_sidecar(weights) is None
    (tmp_path / "net.json").write_text(json.dumps({"weights": "net.pt", "trained": "all"}))
    assert read_sidecar(weights) == {"path": str((tmp_path / "net.json").resolve()),
                                     "content": {"weights": "net.pt", "trained": "all"}}


def test_one_report_has_a_row_per_weight_set(comparison, egomotion_file):
    labels = ["Egomotion", "Random"]
    report = json.loads((comparison / "report" / "report.json").read_text())
    assert report["labels"] == labels
    markdown = (comparison / "report" / "table.md").read_text()
    for measure in ("% significant", "% explained variance", "% of explainable variance"):
        for label in labels:
            assert f"| {measure} | {label} |" in markdown
    fits = {label: load_fit(comparison / f"fit_{label.lower()}") for label in labels}
    assert np.array_equal(fits["Egomotion"].stationary, fits["Random"].stationary)  # the same voxels
    with open(comparison / "report" / "table.csv", newline="") as fh:
        rows = {row["label"]: row for row in csv.DictReader(fh)}
    for label, fit in fits.items():  # each row is its own fit's
        assert fit.spaces == ["conv3", "fc6"]
        for roi in report["rois"]:
            counted = fit.stationary & (fit.roi.astype(str) == roi)
            assert int(rows[label][f"{roi}_n_significant"]) == int(fit.significant[counted].sum())
    stores = json.loads((comparison / "fit_egomotion" / "fit.json").read_text())["stores"]
    assert stores[0]["weights"]["sidecar"]["content"]["untrained_layers"] == ["fc6", "fc7", "fc8"]
    random_notes = open_store(comparison / "features_random").manifest["notes"]
    assert "weights are random (seed 0): an untrained network, not ImageNet features" in random_notes


def test_the_comparison_says_what_it_compared(comparison, egomotion_file):
    text = (comparison / "comparison" / "comparison.md").read_text()
    assert text.count("ImageNet: absent (") == 1 and "the comparison goes on without it" in text
    assert "empty_torch_home" in text  # where it looked
    assert "untrained: classifier (fc6, fc7, fc8)" in text and "weights are random (seed 0)" in text
    record = json.loads((comparison / "comparison" / "comparison.json").read_text())
    assert [w["label"] for w in record["weight_sets"]] == ["Egomotion", "Random"]
    assert record["absent"][0]["label"] == "ImageNet"
    assert record["commands"][0].startswith("p2v extract --study ")
    assert f"--model caffenet --weights {egomotion_file} --layers conv3,fc6" in record["commands"][0]
    assert "--weights random --seed 0" in record["commands"][2]
    assert record["commands"][-1].startswith("p2v report --fit ") and "--labels Egomotion,Random" in record["commands"][-1]
    with open(comparison / "comparison" / "best_layer.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    for label in ("Egomotion", "Random"):
        shares = np.array([[float(v) if v else np.nan for v in r[2:]] for r in body
                           if r[0] == label and r[1].startswith("pct_best_")])
        counts = np.array([int(v) for r in body if r[0] == label and r[1] == "n_significant" for v in r[2:]])
        assert shares.shape == (2, len(header) - 2) and counts.sum() > 0
        np.testing.assert_allclose(shares[:, counts > 0].sum(0), 100.0)
        assert np.isnan(shares[:, counts == 0]).all()


def test_imagenet_joins_only_where_cached(tmp_path, monkeypatch):
    from p2v.weight_sets import AbsentWeightSet, WeightSet, imagenet_weight_set

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    absent = imagenet_weight_set("auto")
    assert isinstance(absent, AbsentWeightSet) and str(tmp_path) in absent.line()
    cached = imagenet_file("alexnet").path
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"")  # only its presence is looked at here; loading it is test_convnet's
    assert imagenet_weight_set("auto") == WeightSet("ImageNet AlexNet", "alexnet", "imagenet")
    assert isinstance(imagenet_weight_set("none"), AbsentWeightSet)
    with pytest.raises(InputError, match="missing.pt: ImageNet CaffeNet weights file does not exist"):
        imagenet_weight_set(str(tmp_path / "missing.pt"))


def test_a_file_that_does_not_fit_is_one_line_and_nothing_is_written(tmp_path, capsys, study, egomotion_file):
    state = torch.load(egomotion_file, weights_only=True)
    state["features.conv1.weight"] = state["features.conv1.weight"][:64]  # AlexNet's 64 conv1 filters
    bad = tmp_path / "bad" / "caffenet.pt"
    bad.parent.mkdir()
    torch.save(state, bad)
    out = tmp_path / "F"
    assert p2v(["extract", "--study", str(study), "--model", "caffenet", "--weights", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"p2v extract: error: {bad}: does not fit caffenet")
    assert "features.conv1.weight is (64, 3, 11, 11), caffenet needs (96, 3, 11, 11)" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]  # no store, no partial sibling
    directory = tmp_path / "DIR"  # the script refuses it before simulating anything
    assert script().main(["--weights", str(bad), "--preset", "tiny", "--out", str(directory)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"egomotion_encoding.py: error: {bad}: does not fit caffenet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]
