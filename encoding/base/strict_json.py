"""JSON that stays strict: NaN and infinities written as null."""
from __future__ import annotations

import numpy as np


def jsonable(value):
    """NaN (empty ROI cells) as null: report.json stays strict JSON."""
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, list):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
