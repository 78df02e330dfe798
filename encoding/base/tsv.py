"""Tab-separated tables as dicts of numpy columns (no pandas dependency)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from .errors import InputError


def _convert(values: list[str]) -> np.ndarray:
    """Column of strings -> int, float, bool or str array; empty cells become NaN."""
    for kind in (int, float):
        try:
            if kind is int and any(v == "" for v in values):
                continue
            return np.array([kind(v) if v != "" else math.nan for v in values])
        except ValueError:
            pass
    lowered = {v.lower() for v in values}
    if lowered <= {"true", "false"}:
        return np.array([v.lower() == "true" for v in values])
    return np.array(values, dtype=object)


def read_tsv(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a TSV with a header row into ``{column: array}``.

    Raises :class:`InputError` when the file is missing, ragged, or lacks a
    ``required`` column.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file is missing", path)
    lines = [line.rstrip("\n").rstrip("\r") for line in path.read_text().splitlines()]
    lines = [line for line in lines if line.strip()]
    if not lines:
        raise InputError("table is empty (no header row)", path)
    header = lines[0].split("\t")
    rows = [line.split("\t") for line in lines[1:]]
    for number, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise InputError(f"line {number} has {len(row)} cells, header has {len(header)}", path)
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", path)
    columns = list(zip(*rows)) if rows else [() for _ in header]
    return {name: _convert(list(col)) for name, col in zip(header, columns)}


def _format(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (float, np.floating)):
        return "" if not np.isfinite(value) else repr(float(value))
    return str(value)


def write_tsv(path: str | Path, table: Mapping[str, np.ndarray]) -> None:
    """Write ``{column: array}`` as TSV; NaN floats become empty cells."""
    names = list(table)
    lengths = {len(table[n]) for n in names}
    if len(lengths) > 1:
        raise ValueError(f"columns of unequal length: { {n: len(table[n]) for n in names} }")
    n_rows = lengths.pop() if lengths else 0
    with open(path, "w") as f:
        f.write("\t".join(names) + "\n")
        for i in range(n_rows):
            f.write("\t".join(_format(table[n][i]) for n in names) + "\n")
