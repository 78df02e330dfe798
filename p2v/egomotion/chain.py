"""``p2v egomotion chain``: Table 2.1 end to end, one resumable command (digits).

The same commands a user runs by hand, each into its own folder of ``--out D``::

    D/pretrain/                      pretrain --method all (egomotion, SFA m=10, m=100), with --snapshots
    D/finetune/                      finetune --pretrained D/pretrain (scratch beside, the same label draws)
    D/finetune_snapshots/<m>_<pairs>/  finetune of each snapshot at the scaling figure's label budgets, no scratch
    D/table/                         table --finetune D/finetune
    D/scaling.png, scaling.csv, scaling.md   error against pairs: every snapshot, the final nets, scratch, the seed

A step whose folder is there is done and kept; an unfinished one continues from its ``.partial`` (pretrain and
finetune checkpoint themselves), so the command run again after any stop picks up where it was. The commands
run in this process through the ``p2v egomotion`` entry point passed in, so each step is exactly its command.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from encoding.base.atomic import atomic_file
from encoding.base.errors import InputError
from p2v.egomotion.files import read_json, say
from features.egomotion.scaling import LABELS, format_points, plot_scaling, read_points, write_points

#: The snapshots the chain writes at the paper budget (pairs); other budgets take none unless asked.
PAPER_SNAPSHOTS = (500_000, 1_000_000, 2_000_000)


def _flag(name: str, value) -> list[str]:
    return [] if value is None else [name, str(value)]


def run_chain(a, command: Callable[[list[str]], int]) -> None:
    """Pretrain, finetune (final nets and snapshots), table, scaling figure into ``a.out``; resumable."""
    out = Path(a.out)
    common = ["--seed", str(a.seed), "--device", a.device, *_flag("--threads", a.threads),
              *(["--quiet"] if a.quiet else []), *(["--no-fast"] if a.fast is False else []),
              *_flag("--compute-dtype", a.compute_dtype)]
    budget = ["--budget", a.budget, "--protocol", a.protocol, "--checkpoint-seconds", str(a.checkpoint_seconds)]
    data = _flag("--mnist", a.mnist)
    snapshots = a.snapshots if a.snapshots is not None else (PAPER_SNAPSHOTS if a.budget == "paper" else ())
    finetune = [*budget, *data, *common, "--runs", str(a.runs), *_flag("--iterations", a.finetune_iterations),
                *_flag("--test-limit", a.test_limit)]

    def step(name: str, folder: Path, args: list[str]) -> None:
        if folder.exists():
            say(f"chain: {name}: done in an earlier run, kept ({folder})")
            return
        say(f"chain: {name} -> {folder}")
        status = command([*args, "--out", str(folder)])
        if status != 0:
            raise InputError(f"the {name} step failed (exit {status}); fix it and run the chain again to continue")

    pretrain = out / "pretrain"
    step("pretrain", pretrain, ["pretrain", "--method", "all", *budget, *data, *common,
                                *_flag("--iterations", a.iterations), *_flag("--batch-size", a.batch_size),
                                *(["--snapshots", ",".join(map(str, snapshots))] if snapshots else [])])
    step("finetune", out / "finetune", ["finetune", "--pretrained", str(pretrain), *finetune,
                                        "--labels", ",".join(map(str, a.labels))])
    protocol = f"{a.protocol}/{a.protocol}"
    # one source per file and pairs: the final nets were pretrained together (the same pairs), and a source per
    # method would read each of their runs, scratch's too, once per method
    final_pairs = sorted({_pairs(pretrain / m) for m in _methods(pretrain)})
    sources = [(protocol, pairs, out / "finetune" / "finetune.csv") for pairs in final_pairs]
    labels = [n for n in a.labels if n in LABELS] or a.labels[:1]
    for folder in _snapshot_folders(pretrain):
        target = out / "finetune_snapshots" / f"{folder.parent.name.removesuffix('_snapshots')}_{folder.name}"
        step(f"finetune snapshot {folder.parent.name}/{folder.name}", target,
             ["finetune", "--pretrained", str(folder), "--no-scratch", *finetune, "--labels", ",".join(map(str, labels))])
        sources.append((protocol, int(folder.name), target / "finetune.csv"))
    step("table", out / "table", ["table", "--finetune", str(out / "finetune")])
    points = read_points(sources, labels=tuple(labels), root=out)
    with atomic_file(out / "scaling.csv") as tmp:
        write_points(points, tmp)
    with atomic_file(out / "scaling.png") as tmp:
        plot_scaling(points, tmp, labels=tuple(labels))
    with atomic_file(out / "scaling.md") as tmp:
        tmp.write_text(format_points(points, labels=tuple(labels)))
    say(f"chain: wrote {out / 'table'} and {out / 'scaling.png'}")


def _methods(pretrain: Path) -> list[str]:
    return sorted(p.name for p in pretrain.iterdir() if (p / "pretrain.json").is_file())


def _pairs(method_folder: Path) -> int:
    return int(read_json(method_folder / "pretrain.json")["pairs_seen"])


def _snapshot_folders(pretrain: Path) -> list[Path]:
    return sorted((f for d in pretrain.glob("*_snapshots") for f in d.iterdir() if (f / "pretrain.json").is_file()),
                  key=lambda f: (f.parent.name, int(f.name)))
