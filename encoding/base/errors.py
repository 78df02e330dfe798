"""The one exception type the command line turns into a one-line message.

Every entry point (``Study`` loading, ``p2v import``, ``extract``, ``fit``,
``tuning``) raises :class:`InputError` for input that is wrong, naming the file
and the problem; ``p2v`` prints ``p2v <command>: error: <message>`` and exits 2.
"""
from __future__ import annotations


class InputError(ValueError):
    """Input that is wrong in a way the user can fix (missing file, bad shape...)."""

    def __init__(self, message: str, path: object | None = None):
        self.path = path
        super().__init__(f"{path}: {message}" if path is not None else message)
