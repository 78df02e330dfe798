"""Killed egomotion jobs resume: SIGKILL mid-run, the same command again, the same weights and table."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from p2v.egomotion.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--budget", "quick", "--threads", "1", "--quiet", "--seed", "3"]
PRETRAIN = ["pretrain", "--method", "egomotion", "--iterations", "40", "--batch-size", "8", "--checkpoint-seconds", "0"]


def _command(args: list[str]) -> list[str]:
    return [sys.executable, "-c", "import sys; from p2v.egomotion.cli import main; sys.exit(main(sys.argv[1:]))",
            *args]


def kill_when(args: list[str], marker: Path, timeout: float = 120) -> None:
    """Start ``p2v egomotion ARGS`` in a child; SIGKILL it as soon as ``marker`` exists."""
    child = subprocess.Popen(_command(args), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + timeout
    while not marker.exists():
        if child.poll() is not None:
            pytest.fail(f"finished before it could be killed: {child.stderr.read()[-2000:]}")
        if time.time() > deadline:
            child.kill()
            pytest.fail("no checkpoint appeared")
        time.sleep(0.005)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=60)
    assert child.returncode == -signal.SIGKILL


def assert_same_state(a: Path, b: Path) -> None:
    sa, sb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k  # bit for bit, not close


def test_killed_pretraining_resumes_to_the_uninterrupted_weights(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main([*PRETRAIN, "--out", str(whole), *TINY]) == 0
    partial = tmp_path / ".killed.partial"
    kill_when([*PRETRAIN, "--out", str(killed), *TINY], partial / "egomotion.checkpoint.pt")
    assert not killed.exists() and (partial / "settings.json").is_file()
    saved = torch.load(partial / "egomotion.checkpoint.pt", weights_only=False)
    assert 0 < saved["iteration"] < 40  # killed mid-run
    # another setting is refused, not mixed in
    assert main([*PRETRAIN[:4], "41", *PRETRAIN[5:], "--out", str(killed), *TINY]) == 2
    assert main([*PRETRAIN, "--out", str(killed), *TINY]) == 0  # the same command continues
    assert not partial.exists()
    for name in ("bcnn.pt", "siamese.pt"):
        assert_same_state(whole / "egomotion" / name, killed / "egomotion" / name)
    assert sorted(p.name for p in killed.iterdir()) == ["egomotion"]
    assert main([*PRETRAIN, "--out", str(killed), *TINY]) == 2  # finished: refused without --force


def _table(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]


def test_killed_finetuning_resumes_to_the_uninterrupted_table(tmp_path):
    pre = tmp_path / "pre"
    assert main(["pretrain", "--method", "egomotion", "--iterations", "3", "--batch-size", "4", "--out", str(pre),
                 *TINY]) == 0
    finetune = ["finetune", "--pretrained", str(pre), "--labels", "100,300", "--runs", "2", "--iterations", "30",
                "--batch-size", "16", "--test-limit", "200", "--protocol", "seed", *TINY]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main([*finetune, "--out", str(whole)]) == 0
    partial = tmp_path / ".killed.partial"
    kill_when([*finetune, "--out", str(killed)], partial / "runs.json")
    assert not killed.exists()
    assert main([*finetune, "--out", str(killed)]) == 0
    assert _table(killed / "finetune.csv") == _table(whole / "finetune.csv")
    assert len(_table(whole / "finetune.csv")) == 2 * 2 * 2  # scratch and egomotion x 2 budgets x 2 runs


SNAPSHOTS = ["--snapshots", "80,160,240"]  # pairs: iterations 10, 20, 30 of 40 x 8


def test_snapshots_survive_a_kill_and_equal_the_uninterrupted_runs(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main([*PRETRAIN, *SNAPSHOTS, "--out", str(whole), *TINY]) == 0
    assert sorted(p.name for p in (whole / "egomotion_snapshots").iterdir()) == ["160", "240", "80"]
    partial = tmp_path / ".killed.partial"
    first = partial / "egomotion_snapshots" / "80" / "pretrain.json"
    kill_when([*PRETRAIN, *SNAPSHOTS, "--out", str(killed), *TINY], first)
    written = first.stat().st_mtime_ns
    assert main([*PRETRAIN, *SNAPSHOTS, "--out", str(killed), *TINY]) == 0  # the same command continues
    assert (killed / "egomotion_snapshots" / "80" / "pretrain.json").stat().st_mtime_ns == written  # kept, not rewritten
    for pairs in (80, 160, 240):
        folder = killed / "egomotion_snapshots" / str(pairs)
        for name in ("bcnn.pt", "siamese.pt"):
            assert_same_state(whole / "egomotion_snapshots" / str(pairs) / name, folder / name)
        info = json.loads((folder / "pretrain.json").read_text())
        assert (info["method"], info["pairs_seen"], info["iteration"]) == ("egomotion", pairs, pairs // 8)
    # the snapshots are the run's weights on the way: each differs from the next and from the final weights
    states = [torch.load(killed / "egomotion_snapshots" / str(p) / "bcnn.pt", weights_only=True) for p in (80, 160, 240)]
    states.append(torch.load(killed / "egomotion" / "bcnn.pt", weights_only=True))
    for a, b in zip(states, states[1:]):
        assert not torch.equal(a["conv1.weight"], b["conv1.weight"])


def test_a_snapshot_is_finetuned_like_any_pretrained_net(tmp_path, monkeypatch):
    """Finetuning a snapshot folder starts from the snapshot's weights: the network handed to the finetuning is,
    tensor for tensor, the snapshot's bcnn.pt, and not the run's final weights (which differ from it)."""
    import features.egomotion.digits_evaluate as evaluate

    pre = tmp_path / "pre"
    assert main(["pretrain", "--method", "egomotion", "--iterations", "4", "--batch-size", "4", "--snapshots", "8",
                 "--out", str(pre), *TINY]) == 0
    started_from = {}
    real = evaluate.finetune_digits

    def recording(bases, *args, **kwargs):
        # copies taken before the first step: what finetuning starts from, not what it ends with
        started_from.update({m: {k: v.detach().clone() for k, v in b.state_dict().items()}
                             for m, b in bases.items() if b is not None})
        return real(bases, *args, **kwargs)

    monkeypatch.setattr(evaluate, "finetune_digits", recording)
    out = tmp_path / "ft"
    assert main(["finetune", "--pretrained", str(pre / "egomotion_snapshots" / "8"), "--no-scratch", "--labels", "100",
                 "--runs", "1", "--iterations", "2", "--test-limit", "50", "--out", str(out), *TINY]) == 0
    info = json.loads((out / "finetune.json").read_text())
    assert info["pretrained"].endswith("8") and list(info["finetune_seconds"]) == ["egomotion"]
    assert list(started_from) == ["egomotion"]
    snapshot = torch.load(pre / "egomotion_snapshots" / "8" / "bcnn.pt", weights_only=True)
    final = torch.load(pre / "egomotion" / "bcnn.pt", weights_only=True)
    assert list(started_from["egomotion"]) == list(snapshot)
    for k in snapshot:
        assert torch.equal(started_from["egomotion"][k], snapshot[k]), k
    assert any(not torch.equal(snapshot[k], final[k]) for k in snapshot)  # the two are told apart


@pytest.mark.parametrize("snapshots, message", [("7", "whole number of batches"), ("320", "not within the run")])
def test_snapshots_outside_the_run_are_refused_before_training(tmp_path, capsys, snapshots, message):
    assert main([*PRETRAIN, "--snapshots", snapshots, "--out", str(tmp_path / "o"), *TINY]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
