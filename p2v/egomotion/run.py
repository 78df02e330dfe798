"""What the ``p2v egomotion`` subcommands run: ``pretrain`` and ``finetune`` pick the digit run
(:mod:`.digits`) or the natural-image one (:mod:`.natural`); ``table`` and ``filters`` are here.

Output folders are written atomically (:func:`encoding.base.atomic.atomic_directory`).

``pretrain --out P`` writes one subfolder per method::

    P/<method>/bcnn.pt          state_dict of the base network (digits)
    P/<method>/caffenet.pt      state_dict of a full features.caffenet.CaffeNet (natural;
                                trunk trained, fc6-fc8 untrained: see caffenet.json)
    P/<method>/siamese.pt       state_dict of the whole siamese network (BCNN + TCNN)
    P/<method>/pretrain.json    configuration, data source, training curve, seconds

``finetune --out F`` writes ``finetune.csv`` (one row per run) and
``finetune.json``; ``table --out T`` writes ``table.csv``, ``table.txt`` and
``table.json``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from encoding.base.atomic import atomic_directory, atomic_file
from encoding.base.errors import InputError
from features.egomotion.state_dicts import load_state
from p2v.egomotion.files import find_weights, read_csv, read_json, say, write_csv, write_json
from p2v.egomotion.settings import FinetuneSettings


# ----------------------------------------------------------------------------- pretrain, finetune


def run_pretrain(a) -> None:
    """``pretrain``: the digit or the natural-image pretraining, by ``a.data``."""
    if a.data == "digits":
        from p2v.egomotion.digits import pretrain_digits_command

        pretrain_digits_command(a)
    else:
        if getattr(a, "snapshots", None):
            raise InputError("--snapshots is for digit pretraining (--data digits)")
        from p2v.egomotion.natural import pretrain_natural_command

        pretrain_natural_command(a)


def pretrained_folders(path: Path) -> list[tuple[Path, dict]]:
    """The pretrained folders at ``path`` (itself, or its subfolders with a ``pretrain.json``), each with it read."""
    if (path / "pretrain.json").is_file():
        folders = [path]
    elif path.is_dir():
        folders = sorted(p for p in path.iterdir() if (p / "pretrain.json").is_file())
    else:
        raise InputError("pretrained folder is missing", path)
    if not folders:
        raise InputError("no pretrain.json here or in its subfolders (run 'p2v egomotion pretrain' first)", path)
    return [(f, read_json(f / "pretrain.json")) for f in folders]


def run_finetune(settings: FinetuneSettings) -> None:
    """``finetune``: the digit finetuning or the natural-image probes, by what ``settings.pretrained`` holds."""
    found = pretrained_folders(settings.pretrained)
    kinds = {info.get("data") for _, info in found}
    if len(kinds) != 1:
        raise InputError(f"mixes pretraining on {sorted(map(str, kinds))}", settings.pretrained)
    if settings.runs < 1:
        raise InputError("--runs must be at least 1")
    if kinds == {"digits"}:
        from p2v.egomotion.digits import finetune_digits_command

        finetune_digits_command(settings, found)
    else:
        from p2v.egomotion.natural import finetune_natural_command

        finetune_natural_command(settings, found)


# ----------------------------------------------------------------------------- table


def run_table(finetune: Path, out: Path, force: bool = False) -> None:
    from features.egomotion.table import (
        SEED_DIGIT_ERRORS,
        aggregate,
        format_digit_table,
        format_probe_table,
        format_transformation_table,
        write_table_csv,
    )

    info = read_json(finetune / "finetune.json")
    with atomic_directory(out, force=force) as tmp:
        if info.get("data") == "digits":
            finetuned = (info.get("protocol") or {}).get("name", "tuned")
            pretrained = info.get("pretrain_protocol") or {}
            runs = read_csv(finetune / "finetune.csv")
            rows = aggregate(runs, {m: f"{pretrained.get(m, '-') if m != 'scratch' else '-'}/{finetuned}"
                                    for m in info["finetune_seconds"]})
            runtime = {m: info["pretrain_seconds"].get(m, 0.0) + s for m, s in info["finetune_seconds"].items()}
            total = sum(runtime.values())
            iterations: dict[int, set[int]] = {}
            for r in runs:
                iterations.setdefault(int(r["n_labels"]), set()).add(int(r["iterations"]))
            notes = list(info.get("notes", [])) + [
                "finetuning iterations by label budget: "
                + ", ".join(f"{n}: {'/'.join(map(str, sorted(i)))}" for n, i in sorted(iterations.items())),
                f"runtime = pretraining + finetuning seconds per method; total {total:.0f} s ({total / 60:.1f} min)",
            ]
            text = format_digit_table(rows, runtime, notes)
            write_table_csv(rows, tmp / "table.csv")
            write_json(tmp / "table.json", {"rows": [r.to_dict() for r in rows], "seed_errors": SEED_DIGIT_ERRORS,
                                             "runtime_seconds": runtime, "total_seconds": total, "notes": notes})
        else:
            probes = read_csv(finetune / "probes.csv")
            acc = info.get("heldout_transformation_accuracy") or {}
            text = format_probe_table(probes, info.get("notes", [])) + "\n\n" + format_transformation_table(
                acc, int(round(1 / info["chance"])), int(info["heldout_pairs"]))
            groups: dict[tuple, list[float]] = {}
            for r in probes:
                groups.setdefault((r["network"], r["layer"], int(r["per_category"])), []).append(float(r["accuracy"]))
            write_csv(tmp / "probes_table.csv", [
                {"network": n, "layer": l, "per_category": k, "accuracy_mean": float(np.mean(v)),
                 "accuracy_sd": float(np.std(v, ddof=1)) if len(v) > 1 else math.nan, "runs": len(v)}
                for (n, l, k), v in sorted(groups.items())
            ])
            write_csv(tmp / "transformation.csv", [{"dimension": k, "accuracy": v, "chance": info["chance"]} for k, v in acc.items()])
        (tmp / "table.txt").write_text(text + "\n")
    say(text)
    say(f"wrote {out}")


# ----------------------------------------------------------------------------- filters


def initial_conv1(folder: Path):
    """conv1 as pretraining started (rebuilt from ``pretrain.json``'s seed: the first layer a run builds)."""
    from features.egomotion.networks import digit_bcnn, natural_trunk
    from features.egomotion.train import seeded

    if not (folder / "pretrain.json").is_file():
        raise InputError("--change needs the pretraining's pretrain.json beside the weights (its seed)", folder)
    info = read_json(folder / "pretrain.json")
    with seeded(int(info["config"]["seed"]), "cpu"):
        base = natural_trunk() if info.get("data") == "natural" else digit_bcnn()
    return base.conv1.weight.detach()


def run_filters(weights: Path, out: Path, force: bool = False, change: bool = False) -> None:
    from features.egomotion.filters import save_filter_figure
    from features.weights import read_sidecar

    weights = find_weights(weights, ("caffenet.pt", "bcnn.pt"))
    state = load_state(weights)
    key = next((k for k in ("features.conv1.weight", "conv1.weight", "base.conv1.weight") if k in state), None)
    if key is None:
        raise InputError("state_dict has no conv1 weights (expected a CaffeNet, BCNN or siamese network)", weights)
    if out.suffix.lower() != ".png":
        raise InputError("the filter figure is written as PNG: give a .png path", out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    title = f"conv1 filters of {weights.parent.name}/{weights.name}"
    sidecar = read_sidecar(weights)  # natural pretraining's caffenet.json says what was trained
    if sidecar is not None:
        title += " (" + sidecar["content"].get("trained", "")[:60] + ")"
    weight = state[key]
    if change:  # what training added: a He-initialised 11x11 filter's noise hides a change of a third of its size
        weight = weight - initial_conv1(weights.parent)
        title = "change by training of the " + title
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out) as tmp:  # an ordinary file: the umask's mode
        save_filter_figure(weight, tmp, title)
    say(f"wrote {out} ({out.stat().st_size // 1024} KB, {state[key].shape[0]} filters)")
