"""Small file helpers shared by the ``p2v egomotion`` subcommands: JSON, CSV, progress lines, and finding the
weights file in a ``pretrain --out`` folder (reading it is :func:`features.egomotion.state_dicts.load_state`)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

from encoding.base.errors import InputError


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, default=str) + "\n")


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc})", path) from None


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        raise InputError("file is missing", path)
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def say(text: str) -> None:
    print(text, flush=True)


def find_weights(path: Path, names: tuple[str, ...]) -> Path:
    """A state_dict file: ``path`` itself, or the first of ``names`` in the folder ``path``, or in its one subfolder
    that has one (a ``pretrain --out`` folder of one method). Several such subfolders are an error that names them."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise InputError("no such file or folder", path)
    here = next((path / n for n in names if (path / n).is_file()), None)
    if here is not None:
        return here
    found = [f for f in (next((sub / n for n in names if (sub / n).is_file()), None)
                         for sub in sorted(p for p in path.iterdir() if p.is_dir())) if f is not None]
    if len(found) == 1:
        return found[0]
    if not found:
        raise InputError(f"no {' or '.join(names)} in this folder or its subfolders", path)
    raise InputError(f"several networks in this folder ({', '.join(f.parent.name for f in found)}): "
                     "give the folder of one", path)
