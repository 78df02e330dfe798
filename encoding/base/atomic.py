"""Atomic outputs: built in a temporary sibling, renamed when complete.

A reader never sees a half-written result: either the finished directory (or
file) is there, or nothing new is (a killed job leaves only a ``.<name>.tmp-*``
sibling; the next run removes stale directories). Long jobs build in a
``.<name>.partial`` sibling instead (:func:`resumable_directory`), kept when
they are killed, so that the same command run again continues.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from .errors import InputError


@contextlib.contextmanager
def atomic_directory(out: str | Path, force: bool = False) -> Iterator[Path]:
    """Yield a temporary directory that becomes ``out`` when the block succeeds.

    Raises :class:`InputError` if ``out`` exists and ``force`` is false.
    On any exception the temporary directory is removed and ``out`` is untouched.
    """
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _publish(tmp, out)


def _publish(built: Path, out: Path) -> None:
    """Rename the finished ``built`` directory to ``out``, replacing an old ``out`` (``force``)."""
    if out.exists():
        trash = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, trash)
        os.replace(built, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(built, out)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a sibling path to write; it replaces ``path`` when the block succeeds.

    The sibling keeps ``path``'s suffix (writers that infer the format from it,
    such as matplotlib, still work) and names the process and thread, so
    concurrent writers never share it. On any exception it is removed and
    ``path`` is untouched.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{threading.get_ident()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def resumable_directory(out: str | Path, settings: dict, force: bool = False) -> Iterator[Path]:
    """Yield ``.<name>.partial`` beside ``out``, kept across failures, renamed to ``out`` on success.

    A long job writes its checkpoints and finished parts there; run again with
    the same ``settings`` (JSON-able), it finds them and continues. With other
    settings it is refused, unless ``force``, which also starts over. A
    finished ``out`` is refused without ``force``.
    """
    import json

    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    partial = out.parent / f".{out.name}.partial"
    recorded = partial / "settings.json"
    wanted = json.loads(json.dumps(settings))  # as it reads back
    if partial.exists() and (force or not recorded.is_file()):
        shutil.rmtree(partial)
    if partial.exists():
        found = json.loads(recorded.read_text())
        if found != wanted:
            changed = sorted(k for k in set(found) | set(wanted) if found.get(k) != wanted.get(k))
            raise InputError(f"an unfinished run with other settings ({', '.join(changed)}) is in {partial.name}; "
                             "run it as it was started, or pass --force to start over", out)
    else:
        partial.mkdir(parents=True)
        with atomic_file(recorded) as tmp:
            tmp.write_text(json.dumps(wanted, indent=1) + "\n")
    yield partial
    recorded.unlink()  # killed before the rename below, the next run starts over: safe, not lost silently
    _publish(partial, out)
