"""``p2v egomotion pretrain|finetune`` on digits: the BCNN by egomotion or slowness (Table 2.1's rows), then
finetuned with few labels beside a network trained from scratch.

Pretraining writes ``P/<method>/bcnn.pt``, ``siamese.pt`` and ``pretrain.json`` (with ``--snapshots`` also
``P/<method>_snapshots/<pairs>/``); finetuning writes ``F/finetune.csv`` (one row per run) and ``finetune.json``.
Both resume an unfinished ``--out``. The training is :mod:`features.egomotion.train` and
:mod:`features.egomotion.digits_evaluate`; this module loads the inputs, checks them, and writes the folders.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from encoding.base.atomic import atomic_directory, atomic_file, resumable_directory
from encoding.base.errors import InputError
from features.egomotion.budgets import FIT_DOUBLINGS, finetune_iterations, get_budget, get_protocol, run_precision
from features.egomotion.digits_data import DigitData
from features.egomotion.state_dicts import load_state
from p2v.egomotion.files import read_json, say, write_csv, write_json
from p2v.egomotion.settings import FinetuneSettings

#: ``--method all``: egomotion and slowness with margins 10 and 100.
DIGIT_METHODS_ALL = (("egomotion", None), ("sfa", 10.0), ("sfa", 100.0))


# ----------------------------------------------------------------------------- pretrain


def pretrain_digits_command(a) -> None:
    """``pretrain --data digits``: each method into ``a.out/<method>/`` (resumable; snapshots on the way)."""
    from features.egomotion.digits_data import load_digit_data
    from features.egomotion.throughput import ThroughputLog
    from features.egomotion.train import SCHEDULES, Checkpoints, Loop, Snapshots, method_name, pretrain_digits

    protocol = get_protocol(a.protocol)
    budget = get_budget(a.budget, protocol, iterations=a.iterations, batch_size=a.batch_size, lr=a.lr)
    precision = run_precision(budget, a.device, a.fast, a.compute_dtype)
    if a.method == "all":
        if a.margin is not None:
            raise InputError("--margin goes with --method sfa; --method all uses margins 10 and 100")
        methods = DIGIT_METHODS_ALL
    else:
        methods = ((a.method, a.margin),)
    names = [method_name(m, margin) for m, margin in methods]  # validates margins before any work
    snapshot_iterations = _snapshot_iterations(getattr(a, "snapshots", None) or [], budget)
    data = load_digit_data(a.mnist, a.download)
    say(f"data: {data.note}")
    say(f"budget: {budget.name}: {budget.iterations} iterations x {budget.batch_size} pairs = {budget.pairs} pairs per method"
        f", device {a.device}")
    say(f"protocol: {protocol.name}: {protocol.note}")
    say(f"precision: {precision.describe()}")
    settings = {"command": "pretrain", "data": "digits", "data_source": data.source, "methods": names,
                "budget": budget.to_dict(), "protocol": protocol.name, "precision": precision.to_dict(), "seed": a.seed,
                "device": str(a.device)}
    with resumable_directory(a.out, settings, force=a.force) as work:
        for (method, margin), name in zip(methods, names):
            folder = work / name
            if (folder / "pretrain.json").is_file():
                say(f"{name}: done in an earlier run, kept")
                continue
            throughput = ThroughputLog(budget.batch_size, precision.dtype, precision.channels_last,
                                       torch.get_num_threads(), say=say)
            checkpoints = Checkpoints(work / f"{name}.checkpoint.pt", a.checkpoint_seconds, throughput=throughput)
            if checkpoints.path.is_file():
                say(f"{name}: resuming from {checkpoints.path.name}")
            snapshots = None
            if snapshot_iterations:
                extra = {"data_source": data.source, "data_note": data.note, "budget": budget.to_dict(),
                         "protocol": protocol.to_dict(), "precision": precision.to_dict(), "seed": a.seed}
                snapshots = Snapshots(tuple(snapshot_iterations), _snapshot_writer(work / f"{name}_snapshots", name,
                                                                                   budget, extra))
            result = pretrain_digits(
                data.train_images, method, margin, budget.iterations, budget.batch_size, budget.lr,
                seed=a.seed, device=a.device, precision=precision,
                loop=Loop(protocol.optimizer, SCHEDULES[protocol.schedule], checkpoints, progress=not a.quiet,
                          snapshots=snapshots),
            )
            with atomic_directory(folder) as part:  # a method is done when its folder is there, whole
                torch.save(result.net.base.state_dict(), part / "bcnn.pt")
                torch.save(result.net.state_dict(), part / "siamese.pt")
                summary = result.summary()
                summary.update(data_source=data.source, data_note=data.note, budget=budget.to_dict(),
                               protocol=protocol.to_dict())
                write_json(part / "pretrain.json", summary)
            checkpoints.path.unlink(missing_ok=True)
            final = {k: round(v, 3) for k, v in result.history[-1].items() if k not in ("iteration", "seconds")}
            say(f"pretrained {name}: {result.pairs_seen} pairs in {result.seconds:.0f} s; last {final}")
    say(f"wrote {a.out}")


def _snapshot_iterations(pairs: list[int], budget) -> list[int]:
    """The iterations at which ``pairs`` pairs have been seen; each a whole number of batches within the run."""
    iterations = []
    for n in pairs:
        if n % budget.batch_size:
            raise InputError(f"--snapshots: {n:,} pairs is not a whole number of batches of {budget.batch_size}")
        if not 0 < n < budget.pairs:
            raise InputError(f"--snapshots: {n:,} pairs is not within the run's {budget.pairs:,}")
        iterations.append(n // budget.batch_size)
    return iterations


def _snapshot_writer(folder: Path, name: str, budget, extra: dict):
    """Write ``folder/<pairs>/`` (bcnn.pt, siamese.pt, pretrain.json) once; keep one already there."""
    def write(iteration: int, net: torch.nn.Module, history: list[dict]) -> None:
        pairs = iteration * budget.batch_size
        target = folder / str(pairs)
        if (target / "pretrain.json").is_file():
            return
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_directory(target, force=True) as part:
            base = {k: v.contiguous() for k, v in net.base.state_dict().items()}
            torch.save(base, part / "bcnn.pt")
            torch.save({k: v.contiguous() for k, v in net.state_dict().items()}, part / "siamese.pt")
            write_json(part / "pretrain.json", {
                "method": name, "data": "digits", "pairs_seen": pairs, "iteration": iteration,
                "snapshot_of": {"iterations": budget.iterations, "pairs": budget.pairs},
                "final": history[-1] if history else {}, "history": history,
                "seconds": history[-1]["seconds"] if history else math.nan, **extra})
        say(f"{name}: snapshot after {pairs:,} pairs (iteration {iteration}) written to {target}")

    return write


# ----------------------------------------------------------------------------- finetune


@dataclass
class DigitSets:
    """The digits a finetuning uses: the data, the test digits, the label budgets that fit, and the notes."""

    data: DigitData
    test_images: np.ndarray
    test_labels: np.ndarray
    n_labels: list[int]
    skipped: list[int]
    notes: list[str]


@dataclass
class PretrainedBases:
    """The networks to finetune by method (``None``: from scratch), and how long each one's pretraining took."""

    nets: dict[str, torch.nn.Module | None]
    pretrain_seconds: dict[str, float]


def finetune_digits_command(settings: FinetuneSettings, found: list[tuple[Path, dict]]) -> None:
    """``finetune`` of digit networks: every method (and scratch) x label budget x run into ``settings.out``.

    Parameters
    ----------
    settings : FinetuneSettings
        The command's options.
    found : list of (Path, dict)
        The pretrained folders and their ``pretrain.json`` (:func:`p2v.egomotion.run.pretrained_folders`).
    """
    from features.egomotion.digits_evaluate import finetune_digits

    protocol = get_protocol(settings.protocol)
    budget = get_budget(settings.budget, protocol, finetune_iterations=settings.iterations,
                        finetune_batch=settings.batch_size, finetune_lr=settings.lr)
    precision = run_precision(budget, settings.device, settings.fast, settings.compute_dtype)
    say(f"protocol: {protocol.name}: {protocol.note}")
    say(f"precision: {precision.describe()}")
    digits = _digit_sets(settings, found)
    bases = _pretrained_bases(found, settings.scratch)
    trainings = _finetune_trainings(settings.iterations, budget, protocol, digits.n_labels, settings.until_fit)
    training_record = {str(n): asdict(t) for n, t in trainings.items()}
    iterations = ", ".join(f"{n}: {t.iterations}" for n, t in trainings.items())
    rule = (f"from, doubling until the labelled digits are fitted (at most {FIT_DOUBLINGS} times)"
            if settings.until_fit else "every method alike")
    say(f"finetuning {', '.join(bases.nets)}, {settings.runs} runs, iterations by label budget {iterations} ({rule}), "
        f"testing on {len(digits.test_labels)} digits")
    resume_key = _resume_key(settings, found, digits, training_record, precision, list(bases.nets))
    with resumable_directory(settings.out, resume_key, force=settings.force) as work:
        progress_file = work / "runs.json"
        done = _runs_done(progress_file)
        start = time.perf_counter()
        runs = finetune_digits(
            bases.nets, digits.data.train_images, digits.data.train_labels, digits.test_images, digits.test_labels,
            trainings, settings.runs, seed=settings.seed, device=settings.device, precision=precision,
            progress=not settings.quiet, done=done, on_run=_run_recorder(progress_file, done),
        )
        seconds = time.perf_counter() - start + sum(r.seconds for r in done.values())
        write_csv(work / "finetune.csv", [r.to_dict() for r in runs])
        write_json(work / "finetune.json", {
            "data": "digits", "data_source": digits.data.source, "notes": digits.notes, "n_labels": digits.n_labels,
            "skipped_n_labels": digits.skipped, "runs": settings.runs, "n_test": len(digits.test_labels),
            "budget": budget.to_dict(), "protocol": protocol.to_dict(), "training": training_record,
            "precision": precision.to_dict(), "seed": settings.seed, "pretrained": str(settings.pretrained),
            "pretrain_seconds": bases.pretrain_seconds,
            "pretrain_protocol": {i["method"]: (i.get("protocol") or {}).get("name", "tuned") for _, i in found},
            "finetune_seconds": {m: float(sum(r.seconds for r in runs if r.method == m)) for m in bases.nets},
            "seconds": seconds,
        })
        progress_file.unlink()
    _say_errors(runs, list(bases.nets), digits.n_labels)
    say(f"wrote {settings.out}")


def _digit_sets(settings: FinetuneSettings, found: list[tuple[Path, dict]]) -> DigitSets:
    """Load the digits; note (and say) a pretraining on other data, label budgets that do not fit, a test limit."""
    from features.egomotion.digits_data import allowed_budgets, load_digit_data

    data = load_digit_data(settings.mnist, settings.download)
    say(f"data: {data.note}")
    notes = [data.note]
    for folder, info in found:
        if info.get("data_source") != data.source:
            msg = f"{folder.name} was pretrained on {info.get('data_source')}, finetuned on {data.source}"
            say(f"warning: {msg}")
            notes.append(msg)
    n_labels, skipped = allowed_budgets(data, settings.labels)
    if skipped:
        msg = f"{data.source} has {len(data.train_labels)} training digits: label budgets {skipped} skipped"
        say(f"note: {msg}")
        notes.append(msg)
    if not n_labels:
        raise InputError(f"no label budget fits the {len(data.train_labels)} training digits")
    test_x, test_y = data.test_images, data.test_labels
    if settings.test_limit:
        test_x, test_y = test_x[: settings.test_limit], test_y[: settings.test_limit]
        notes.append(f"tested on the first {len(test_y)} of {len(data.test_labels)} test digits only")
    return DigitSets(data, test_x, test_y, n_labels, skipped, notes)


def _pretrained_bases(found: list[tuple[Path, dict]], scratch: bool) -> PretrainedBases:
    """Each pretrained BCNN loaded, in the table's method order, after ``scratch`` (None) when asked for."""
    from features.egomotion.networks import digit_bcnn
    from features.egomotion.table import METHOD_ORDER

    def order(item: tuple[Path, dict]) -> int:
        method = item[1]["method"]
        return METHOD_ORDER.index(method) if method in METHOD_ORDER else 99

    nets: dict[str, torch.nn.Module | None] = {"scratch": None} if scratch else {}
    seconds = {}
    for folder, info in sorted(found, key=order):
        base = digit_bcnn()
        base.load_state_dict(load_state(folder / "bcnn.pt"))
        nets[info["method"]] = base
        seconds[info["method"]] = info.get("seconds", math.nan)
    return PretrainedBases(nets, seconds)


def _finetune_trainings(iterations: int | None, budget, protocol, n_labels: list[int], until_fit: bool = False) -> dict:
    """The training of each label budget: exactly ``iterations`` when given, else the budget's rule (more
    iterations for larger labelled sets: :func:`features.egomotion.budgets.finetune_iterations`); ``until_fit``
    starts the stopping rule there (:data:`features.egomotion.budgets.FIT_DOUBLINGS`)."""
    from features.egomotion.digits_evaluate import Training

    if until_fit and protocol.finetune_schedule != "constant":
        raise InputError(f"--until-fit needs a constant finetuning schedule (--protocol seed); protocol "
                         f"{protocol.name!r} has {protocol.finetune_schedule!r}")
    return {n: Training(iterations or finetune_iterations(budget, n), budget.finetune_batch, budget.finetune_lr,
                        protocol.optimizer, protocol.finetune_schedule, FIT_DOUBLINGS if until_fit else 0)
            for n in n_labels}


def _resume_key(settings: FinetuneSettings, found: list[tuple[Path, dict]], digits: DigitSets, training: dict,
                precision, methods: list[str]) -> dict:
    """What an unfinished ``--out`` must have been started with to be continued."""
    from features.weights import file_sha256

    return {"command": "finetune", "data": "digits", "data_source": digits.data.source, "methods": methods,
            "n_labels": digits.n_labels, "runs": settings.runs, "n_test": len(digits.test_labels),
            "training": training,
            "precision": precision.to_dict(), "seed": settings.seed,
            "pretrained": str(Path(settings.pretrained).resolve()),
            "pretrained_sha256": {i["method"]: file_sha256(f / "bcnn.pt") for f, i in found}}


def _runs_done(progress_file: Path) -> dict:
    """The runs an earlier, interrupted run of the command finished, by ``(method, n_labels, run)``."""
    from features.egomotion.digits_evaluate import FinetuneRun

    if not progress_file.is_file():
        return {}
    done = {(r["method"], r["n_labels"], r["run"]): FinetuneRun(**r) for r in read_json(progress_file)}
    say(f"resuming: {len(done)} runs done in an earlier run")
    return done


def _run_recorder(progress_file: Path, done: dict):
    """A callback that adds each finished run to ``progress_file`` (after those in ``done``), atomically."""
    finished = list(done.values())

    def record(run) -> None:
        finished.append(run)
        with atomic_file(progress_file) as tmp:
            write_json(tmp, [r.to_dict() for r in finished])

    return record


def _say_errors(runs: list, methods: list[str], n_labels: list[int]) -> None:
    """One line per method: its mean test error at each label budget."""
    for m in methods:
        errs = {n: np.mean([r.error for r in runs if r.method == m and r.n_labels == n]) for n in n_labels}
        say(f"{m:>10}: " + "  ".join(f"{n}: {100 * e:.1f}%" for n, e in errs.items()))
