"""The whole chain through ``p2v.egomotion.cli.main`` at a tiny size, and its errors."""
import csv
import json
import os

import numpy as np
import pytest
import torch

from features.caffenet import CaffeNet
from p2v.egomotion.cli import main

TINY = ["--budget", "quick", "--threads", "1", "--quiet", "--seed", "0"]


def test_digit_chain_pretrain_finetune_table(tmp_path, capsys):
    pre, fin, tab = tmp_path / "pre", tmp_path / "fin", tmp_path / "tab"
    assert main(["pretrain", "--method", "all", "--iterations", "2", "--batch-size", "4", "--out", str(pre), *TINY]) == 0
    assert sorted(p.name for p in pre.iterdir()) == ["egomotion", "sfa_m10", "sfa_m100"]
    info = json.loads((pre / "sfa_m100" / "pretrain.json").read_text())
    assert info["config"]["margin"] == 100 and info["pairs_seen"] == 8 and info["data_source"] == "sklearn-digits"
    assert main([
        "finetune", "--pretrained", str(pre), "--labels", "100,300,10000", "--runs", "2", "--iterations", "3",
        "--batch-size", "8", "--test-limit", "50", "--out", str(fin), *TINY,
    ]) == 0
    out = capsys.readouterr().out
    assert "FALLBACK" in out and "[10000] skipped" in out  # the bundled digits allow 1297 labels
    assert main(["table", "--finetune", str(fin), "--out", str(tab)]) == 0
    with open(tab / "table.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["method", "n_labels", "error_mean", "error_sd", "runs", "protocol", "train_error_mean"]
    assert {r["protocol"] for r in rows} == {"-/tuned", "tuned/tuned"}
    assert [(r["method"], r["n_labels"]) for r in rows] == [
        (m, n) for m in ("scratch", "sfa_m10", "sfa_m100", "egomotion") for n in ("100", "300")
    ]
    with open(fin / "finetune.csv", newline="") as fh:
        runs = list(csv.DictReader(fh))
    for r in rows:  # the table aggregates the runs it was given
        errs = [float(x["error"]) for x in runs if x["method"] == r["method"] and x["n_labels"] == r["n_labels"]]
        assert int(r["runs"]) == 2 == len(errs)
        assert float(r["error_mean"]) == pytest.approx(np.mean(errs), abs=1e-5)
        assert float(r["error_sd"]) == pytest.approx(np.std(errs, ddof=1), abs=1e-5)
        assert all(e == pytest.approx(round(e * 50) / 50) for e in errs)  # errors count wrong digits out of 50
    assert {x["iterations"] for x in runs} == {"3"}  # --iterations: exactly that many at every label budget
    text = capsys.readouterr().out
    assert "(seed 20.1)" in text and "runtime" in text and "SFA (m=100)" in text  # the seed's Table 2.1 beside ours
    assert main(["table", "--finetune", str(fin), "--out", str(tab)]) == 2  # refuses to overwrite


def test_natural_chain_weights_load_into_caffenet(tmp_path, capsys):
    pre = tmp_path / "nat"
    assert main([
        "pretrain", "--data", "natural", "--iterations", "2", "--batch-size", "2", "--crop-size", "67",
        "--n-images", "12", "--image-size", "96", "--heldout-pairs", "8", "--out", str(pre), *TINY,
    ]) == 0
    state = torch.load(pre / "egomotion" / "caffenet.pt", weights_only=True)
    CaffeNet().load_state_dict(state)  # strict: every key of the full CaffeNet is there
    sidecar = json.loads((pre / "egomotion" / "caffenet.json").read_text())
    assert "untrained" in sidecar and "fc6" in sidecar["untrained"]
    assert set(sidecar["heldout_transformation_accuracy"]) == {"tx", "ty", "zoom", "rotation"}
    siamese = torch.load(pre / "egomotion" / "siamese.pt", weights_only=True)
    torch.testing.assert_close(state["features.conv1.weight"], siamese["base.conv1.weight"])
    # --change subtracts the initialisation the run started from: rebuilt from its seed, it is the trained
    # weights' nearest (two small steps away), far nearer than another seed's
    from p2v.egomotion.run import initial_conv1

    trained = state["features.conv1.weight"]
    near = float((trained - initial_conv1(pre / "egomotion")).norm())
    info = json.loads((pre / "egomotion" / "pretrain.json").read_text())
    info["config"]["seed"] += 1
    other = tmp_path / "other"
    other.mkdir()
    (other / "pretrain.json").write_text(json.dumps(info))
    assert 0 < near < 0.2 * float((trained - initial_conv1(other)).norm())
    assert main(["filters", "--weights", str(pre / "egomotion"), "--change", "--out", str(tmp_path / "d.png")]) == 0
    png = tmp_path / "conv1.png"
    assert main(["filters", "--weights", str(pre / "egomotion"), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    umask = os.umask(0)
    os.umask(umask)
    assert png.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600
    fin, tab = tmp_path / "fin", tmp_path / "tab"
    assert main(["finetune", "--pretrained", str(pre), "--n-images", "40", "--per-category", "3", "--runs", "1",
                 "--out", str(fin), *TINY]) == 0
    assert main(["table", "--finetune", str(fin), "--out", str(tab)]) == 0
    text = capsys.readouterr().out
    assert "Transformation accuracy" in text and "untrained" in text
    with open(tab / "probes_table.csv", newline="") as fh:
        probes = list(csv.DictReader(fh))
    assert {(p["network"], p["layer"]) for p in probes} == {
        (n, f"conv{i}") for n in ("egomotion", "untrained") for i in range(1, 6)
    }


def test_natural_slowness_writes_a_caffenet_and_its_distances(tmp_path):
    pre = tmp_path / "sfa"
    assert main([
        "pretrain", "--data", "natural", "--method", "sfa", "--margin", "100", "--iterations", "2", "--batch-size", "4",
        "--crop-size", "67", "--n-images", "12", "--image-size", "96", "--out", str(pre), *TINY,
    ]) == 0
    CaffeNet().load_state_dict(torch.load(pre / "sfa_m100" / "caffenet.pt", weights_only=True))
    info = json.loads((pre / "sfa_m100" / "pretrain.json").read_text())
    assert info["method"] == "sfa_m100" and info["config"]["margin"] == 100 and info["config"]["top"] is None
    assert {"d_close", "d_far"} <= set(info["history"][-1])
    assert not (pre / "sfa_m100" / "transformation_accuracy.csv").exists()  # no top network to ask


def test_errors_are_one_line(tmp_path, capsys):
    assert main(["finetune", "--pretrained", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("p2v egomotion: error:") and "nope" in err[0]
    assert main(["pretrain", "--method", "sfa", "--out", str(tmp_path / "o")]) == 2
    assert "margin" in capsys.readouterr().err
    assert main(["pretrain", "--mnist", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "train-images-idx3-ubyte" in capsys.readouterr().err
    for sub in ("pretrain", "finetune", "table", "filters"):
        assert main([sub, "--help"]) == 0
        assert "usage: p2v egomotion" in capsys.readouterr().out


def test_weights_are_found_in_a_method_folder_or_a_pretrain_folder_of_one_method(tmp_path):
    from encoding.base.errors import InputError
    from p2v.egomotion.files import find_weights

    pre = tmp_path / "pre"
    (pre / "sfa_m100").mkdir(parents=True)
    (pre / "sfa_m100" / "caffenet.pt").write_bytes(b"")
    names = ("caffenet.pt", "bcnn.pt")
    assert find_weights(pre / "sfa_m100" / "caffenet.pt", names) == pre / "sfa_m100" / "caffenet.pt"
    assert find_weights(pre / "sfa_m100", names) == pre / "sfa_m100" / "caffenet.pt"
    assert find_weights(pre, names) == pre / "sfa_m100" / "caffenet.pt"  # the one method, whatever its name
    (pre / "egomotion").mkdir()
    (pre / "egomotion" / "bcnn.pt").write_bytes(b"")
    with pytest.raises(InputError, match="several networks.*egomotion, sfa_m100"):
        find_weights(pre, names)
    with pytest.raises(InputError, match="no caffenet.pt in this folder or its subfolders"):
        find_weights(pre / "egomotion", ("caffenet.pt",))


def _csv_rows(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _files_and_stamps(folder) -> dict:
    """Every file under ``folder``: its bytes and its modification time (ns), by relative path."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_chain_runs_end_to_end_at_a_tiny_budget_and_resumes(tmp_path, capsys):
    """pretrain (all methods, a snapshot each) -> finetune -> snapshot finetunes -> table -> scaling, then again:
    the table's rows are the methods (parsed, not searched for), each scaling point is the mean and sd of the runs
    in the finetune.csv it names, at the pairs that network had seen, and the rerun leaves every step's files as
    they were, bytes and modification times."""
    egomotion = main

    out = tmp_path / "chain"
    args = ["chain", "--budget", "quick", "--iterations", "4", "--batch-size", "4", "--snapshots", "8",
            "--labels", "100", "--runs", "1", "--finetune-iterations", "2", "--test-limit", "50", "--threads", "1",
            "--quiet", "--out", str(out)]
    assert egomotion(args) == 0
    methods = {"egomotion", "sfa_m10", "sfa_m100"}
    assert {p.name for p in (out / "pretrain").iterdir()} == methods | {f"{m}_snapshots" for m in methods}
    assert {p.name for p in (out / "finetune_snapshots").iterdir()} == {f"{m}_8" for m in methods}
    table = _csv_rows(out / "table" / "table.csv")
    assert sorted((r["method"], r["n_labels"]) for r in table) == sorted((m, "100") for m in methods | {"scratch"})
    points = _csv_rows(out / "scaling.csv")
    # every method at its snapshot (8 pairs) and at the end (16 pairs), scratch once at 0
    assert sorted((p["method"], int(p["pairs"])) for p in points) == sorted(
        [("scratch", 0)] + [(m, n) for m in methods for n in (8, 16)])
    for p in points:
        method, pairs = p["method"], int(p["pairs"])
        final = method == "scratch" or pairs == json.loads(
            (out / "pretrain" / method / "pretrain.json").read_text())["pairs_seen"]
        assert p["source"] == ("finetune/finetune.csv" if final else f"finetune_snapshots/{method}_{pairs}/finetune.csv")
        errors = [float(r["error"]) for r in _csv_rows(out / p["source"])
                  if r["method"] == method and r["n_labels"] == p["n_labels"]]
        assert int(p["runs"]) == len(errors) == 1
        assert float(p["error_mean"]) == pytest.approx(np.mean(errors), abs=1e-12)
    assert (out / "scaling.png").stat().st_size > 0
    steps = ("pretrain", "finetune", "finetune_snapshots", "table")
    before = {step: _files_and_stamps(out / step) for step in steps}
    capsys.readouterr()
    assert egomotion(args) == 0  # again: every step is there and kept
    assert {step: _files_and_stamps(out / step) for step in steps} == before
    assert _csv_rows(out / "scaling.csv") == points
    said = capsys.readouterr().out
    assert said.count("done in an earlier run, kept") == 3 + 3  # pretrain, finetune, table + three snapshot finetunes
