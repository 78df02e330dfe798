"""Cells of the report's tables: mean ± sd, numbers in CSV, text escaped for CSV and LaTeX."""
from __future__ import annotations

import numpy as np


def cell(mean: float, sd: float, digits: int, pm: str = "±") -> str:
    if not np.isfinite(mean):
        return "–" if pm == "±" else "--"
    return f"{mean:.{digits}f} {pm} {sd:.{digits}f}"


def num(value: float) -> str:
    return "" if not np.isfinite(value) else repr(float(value))


def csv_text(text: str) -> str:
    return f'"{text}"' if any(c in text for c in ',"\n') else text


def tex(text: str) -> str:
    for char, escaped in (("\\", "\\textbackslash{}"), ("%", "\\%"), ("_", "\\_"), ("&", "\\&"), ("#", "\\#"), ("±", "$\\pm$"), ("<", "$<$"), (">", "$>$")):
        text = text.replace(char, escaped)
    return text

