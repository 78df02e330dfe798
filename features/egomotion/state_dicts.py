"""Reading a saved state_dict file (the weights pretraining writes), with a one-line :class:`InputError`."""
from __future__ import annotations

from pathlib import Path

import torch

from encoding.base.errors import InputError


def load_state(path: Path) -> dict:
    """The state_dict saved in ``path`` (on the CPU, tensors only).

    Raises
    ------
    InputError
        When the file is missing or holds no readable state_dict.
    """
    if not path.is_file():
        raise InputError("weights file is missing", path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"cannot read a state_dict ({type(exc).__name__}: {exc})", path) from None
