"""The feature store: one ``<space>.npy`` per feature space plus ``manifest.json``.

Layout (contract, docs/formats.md "Feature store")::

    manifest.json     what made the features (model, weights, preprocessing,
                      images_sha256, dtype, layers) and their shapes
    conv1.npy ...     (N_train + N_test, p) float32 or float16, training images
                      first, in the study's order

A store is built in place under ``.<name>.partial`` by :class:`StoreWriter`:
rows are written in chunks into preallocated ``.npy`` files through short-lived
memory maps (a layer never has to fit in memory), and ``manifest.json`` records
``rows_done`` after the data are flushed, so a killed extraction resumes where
it stopped. Only a complete store is renamed to its final name.

Over 400 lines: one format, its writer and its reader, which must agree line by line.
"""
from __future__ import annotations

import json
import os
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from encoding.base.errors import InputError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
DTYPES = ("float32", "float16")
#: Manifest fields that decide whether a store holds the features asked for.
FINGERPRINT_FIELDS = (
    "model", "layers", "nodes", "weights", "preprocessing", "images_sha256", "n_train", "n_test", "dtype", "fast",
)


def partial_path(out: str | Path) -> Path:
    """Where ``out`` is built until complete: ``.<name>.partial`` beside it."""
    out = Path(out)
    return out.parent / f".{out.name}.partial"


@dataclass
class FeatureStore:
    """A complete feature store on disk (open it with :func:`open_store`)."""

    path: Path
    manifest: dict

    @property
    def spaces(self) -> list[str]:
        """Space names, in layer order."""
        return list(self.manifest["layers"])

    @property
    def n_train(self) -> int:
        return int(self.manifest["n_train"])

    @property
    def n_test(self) -> int:
        return int(self.manifest["n_test"])

    @property
    def n_images(self) -> int:
        return self.n_train + self.n_test

    def _space(self, space: str) -> dict:
        if space not in self.manifest["spaces"]:
            raise InputError(f"has no space {space!r} (it has {', '.join(self.spaces)})", self.path)
        return self.manifest["spaces"][space]

    def shape(self, space: str) -> tuple[int, ...]:
        """Per-image activation shape, e.g. (64, 55, 55) for a conv layer or (4096,)."""
        return tuple(int(s) for s in self._space(space)["shape"])

    def n_features(self, space: str) -> int:
        return int(self._space(space)["n_features"])

    def load(self, space: str, mmap: bool = True) -> np.ndarray:
        """The (N_train + N_test, p) array of ``space``, memory-mapped read-only by default."""
        file = self.path / self._space(space)["file"]
        if not file.is_file():
            raise InputError("file is missing from the feature store", file)
        try:
            array = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
        except Exception as exc:
            raise InputError(f"cannot be read as a .npy array ({type(exc).__name__}: {exc})", file) from None
        expected = (self.n_images, self.n_features(space))
        if array.shape != expected or str(array.dtype) != self.manifest["dtype"]:
            raise InputError(
                f"is {array.dtype} {array.shape}, the manifest says {self.manifest['dtype']} {expected}", file
            )
        return array


def _read_manifest(path: Path) -> dict:
    file = path / MANIFEST
    if not file.is_file():
        raise InputError("is not a feature store (manifest.json is missing)", path)
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"is not valid JSON ({exc})", file) from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise InputError(f"format_version {manifest.get('format_version')} is not supported", file)
    return manifest


def open_store(path: str | Path) -> FeatureStore:
    """Open a complete feature store; :class:`InputError` if missing, interrupted or incomplete."""
    path = Path(path)
    if not path.is_dir():
        if partial_path(path).is_dir():
            raise InputError(
                f"does not exist: an extraction was interrupted ({partial_path(path).name} holds its progress); "
                "rerun p2v extract with the same arguments to resume",
                path,
            )
        raise InputError("feature store does not exist", path)
    manifest = _read_manifest(path)
    if not manifest.get("complete"):
        raise InputError(
            f"is incomplete (an interrupted extraction: {manifest.get('rows_done', 0)} of "
            f"{manifest.get('n_train', 0) + manifest.get('n_test', 0)} images); rerun p2v extract to resume",
            path,
        )
    store = FeatureStore(path=path, manifest=manifest)
    for space in store.spaces:
        file = path / store._space(space)["file"]
        if not file.is_file():
            raise InputError("file is missing from the feature store", file)
    return store


def normalise(value):
    """JSON round trip, so that tuples and lists, numpy and Python scalars compare equal."""
    return json.loads(json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def fingerprint(manifest: Mapping) -> dict:
    return {k: normalise(manifest.get(k)) for k in FINGERPRINT_FIELDS}


def describe_weights(weights: Mapping | None) -> str:
    if not weights:
        return "none"
    kind = weights.get("kind")
    if kind == "random":
        return f"random, seed {weights.get('seed')}"
    if kind in ("file", "imagenet"):
        where = weights.get("name") or weights.get("path")
        return f"{kind} {where} (state_dict sha256 {str(weights.get('state_dict_sha256'))[:12]})"
    return str(kind)


def _fingerprint_differences(stored: Mapping, wanted: Mapping) -> list[str]:
    """One phrase per field in which two fingerprints differ, e.g. ``weights (store: ...; now: ...)``."""
    out = []
    for field in FINGERPRINT_FIELDS:
        a, b = normalise(stored.get(field)), normalise(wanted.get(field))
        if field == "weights" and a and b and "state_dict_sha256" in a and "state_dict_sha256" in b:
            same = a["state_dict_sha256"] == b["state_dict_sha256"]  # where the file lives does not matter
            a_text, b_text = describe_weights(a), describe_weights(b)
        else:
            same = a == b
            a_text, b_text = _short(a), _short(b)
        if not same:
            out.append(f"{field} (store: {a_text}; now: {b_text})")
    return out


def _short(value) -> str:
    text = json.dumps(value, sort_keys=True) if not isinstance(value, str) else value
    return text if len(text) <= 80 else text[:77] + "..."


def check_existing(out: str | Path, wanted: Mapping, force: bool = False) -> FeatureStore | None:
    """The store at ``out`` if it is complete and holds ``wanted``; None when it must be (re)built.

    ``force`` rebuilds whatever is there. Otherwise raises :class:`InputError` when ``out``
    holds something else, saying which fingerprint field differs.
    """
    out = Path(out)
    if force or not out.exists():
        return None
    if not out.is_dir() or not (out / MANIFEST).is_file():
        raise InputError("exists and is not a feature store; pass --force to replace it", out)
    store = open_store(out)
    diffs = _fingerprint_differences(fingerprint(store.manifest), wanted)
    if not diffs:
        return store
    raise InputError(f"was extracted with a different {'; '.join(diffs)}; pass --force to rebuild", out)


def _write_json(path: Path, value: dict) -> None:
    """Write, fsync and rename: a reader (or a resumed run) sees the old or the new file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(value, indent=2) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_arrays(out: str | Path, arrays: Mapping[str, np.ndarray], manifest: Mapping, **fields) -> FeatureStore:
    """Write features already in memory as a store: one (N, ...) array per space, training images first.

    ``manifest`` is :class:`StoreWriter`'s less ``spaces``, which the arrays'
    per-image shapes fill in; ``fields`` go to :meth:`StoreWriter.finish`. One
    chunk, no checkpoints: for synthetic or precomputed features (tests, benchmarks).
    """
    n = len(next(iter(arrays.values())))
    full = {**manifest, "spaces": {k: {"shape": list(np.shape(v)[1:])} for k, v in arrays.items()}}
    writer = StoreWriter(out, full, batch_size=max(n, 1), checkpoint_seconds=0, log=lambda *_: None)
    for start, stop in writer.chunks():
        window = writer.window(start, stop)
        for name, dest in window.items():
            dest[:] = arrays[name][start:stop]
        del window, dest  # the memory maps are released before the commit flushes them
        writer.commit(stop)
    return writer.finish(**fields)


class StoreWriter:
    """Fill a feature store chunk by chunk, resumably, under ``.<name>.partial``.

    Parameters
    ----------
    out : path
        Final store directory.
    manifest : dict
        Everything but the bookkeeping: the :data:`FINGERPRINT_FIELDS`, ``n_train``,
        ``n_test`` and ``spaces`` (``{name: {"shape": per-image shape, ...}}``).
    batch_size : int
        Rows per chunk. A resumed build keeps the batch size it started with, so
        that its chunks, and so its bytes, are those of an uninterrupted run.
    checkpoint_seconds : float
        Flush data and record ``rows_done`` about this often, in a background
        thread (0: synchronously after every chunk); :meth:`finish` flushes the rest.
    on_checkpoint : callable, optional
        Called with ``rows_done`` after each checkpoint (progress reporting, tests).
    log : callable
        Where to say what happens (resume, discard).

    Use: ``for start, stop in writer.chunks(): writer.window(start, stop)`` ->
    fill the arrays -> ``writer.commit(stop)``; then ``writer.finish()``.
    """

    def __init__(
        self,
        out: str | Path,
        manifest: Mapping,
        batch_size: int,
        checkpoint_seconds: float = 2.0,
        on_checkpoint: Callable[[int], None] | None = None,
        log: Callable[[str], None] = print,
    ):
        if manifest["dtype"] not in DTYPES:
            raise InputError(f"dtype {manifest['dtype']!r} is not one of {', '.join(DTYPES)}")
        if batch_size < 1:
            raise InputError(f"batch size must be at least 1, got {batch_size}")
        self.out = Path(out)
        self.dir = partial_path(self.out)
        self.checkpoint_seconds = float(checkpoint_seconds)
        self.on_checkpoint = on_checkpoint
        self.log = log
        self.n_images = int(manifest["n_train"]) + int(manifest["n_test"])
        resumed = self._resumable(manifest)
        if resumed is not None:
            self.manifest = resumed
            if resumed["batch_size"] != batch_size:
                log(f"resuming with the batch size it started with ({resumed['batch_size']}, not {batch_size})")
            log(f"resuming the interrupted extraction in {self.dir} at image {resumed['rows_done']} of {self.n_images}")
        else:
            self._create(manifest, batch_size)
        self.batch_size = int(self.manifest["batch_size"])
        self.rows_done = int(self.manifest["rows_done"])
        self._offsets = {}
        for name, space in self.manifest["spaces"].items():
            header = np.load(self.dir / space["file"], mmap_mode="r")
            self._offsets[name] = (header.offset, header.dtype, int(space["n_features"]))
            del header
        self._last_checkpoint = time.monotonic()
        self._windows: dict[str, np.memmap] = {}
        self._flushing: tuple[threading.Thread, int, dict] | None = None

    def _resumable(self, manifest: Mapping) -> dict | None:
        """The partial build's manifest if it can be continued, else None (saying why)."""
        if not self.dir.is_dir():
            return None
        why = None
        try:
            old = _read_manifest(self.dir)
        except InputError as exc:
            old, why = None, str(exc)
        if old is not None:
            diffs = _fingerprint_differences(fingerprint(old), fingerprint(manifest))
            if diffs:
                why = f"it was made with a different {'; '.join(diffs)}"
            elif normalise({k: v["shape"] for k, v in old["spaces"].items()}) != normalise(
                {k: v["shape"] for k, v in manifest["spaces"].items()}
            ):
                why = "its layer shapes differ"
            else:
                for space in old["spaces"].values():
                    file = self.dir / space["file"]
                    try:
                        arr = np.load(file, mmap_mode="r")
                        ok = arr.shape == (self.n_images, space["n_features"]) and str(arr.dtype) == old["dtype"]
                    except Exception:
                        ok = False
                    if not ok:
                        why = f"{file.name} is missing or damaged"
                        break
        if why is None:
            return old
        self.log(f"discarding the interrupted extraction in {self.dir}: {why}; rebuilding")
        shutil.rmtree(self.dir)
        return None

    def _create(self, manifest: Mapping, batch_size: int) -> None:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.dir.mkdir()
        full = dict(normalise(dict(manifest)))
        full["format_version"] = FORMAT_VERSION
        spaces = {}
        for name, space in full["spaces"].items():
            n_features = int(np.prod(space["shape"]))
            spaces[name] = {**space, "file": f"{name}.npy", "n_features": n_features}
            # Preallocated (a sparse file): chunks land at their rows, in any run.
            array = np.lib.format.open_memmap(
                self.dir / f"{name}.npy", mode="w+", dtype=full["dtype"], shape=(self.n_images, n_features)
            )
            del array
        full.update(spaces=spaces, layers=list(spaces), batch_size=int(batch_size), rows_done=0, complete=False)
        self.manifest = full
        _write_json(self.dir / MANIFEST, full)

    def chunks(self) -> list[tuple[int, int]]:
        """(start, stop) of the chunks still to write."""
        return [(s, min(s + self.batch_size, self.n_images)) for s in range(self.rows_done, self.n_images, self.batch_size)]

    def window(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Writable (stop - start, p) arrays, one per space, mapped onto rows start:stop of the files."""
        if start != self.rows_done or not start < stop <= self.n_images:
            raise ValueError(f"chunk {start}:{stop} does not continue at row {self.rows_done}")
        self._windows = {}
        for name, (offset, dtype, p) in self._offsets.items():
            self._windows[name] = np.memmap(
                self.dir / f"{name}.npy",
                dtype=dtype,
                mode="r+",
                offset=offset + start * p * dtype.itemsize,
                shape=(stop - start, p),
            )
        return dict(self._windows)

    def commit(self, stop: int) -> None:
        """Rows up to ``stop`` are written; unmap them and checkpoint when due.

        With ``checkpoint_seconds > 0`` the flush runs in a background thread while
        the next chunks are computed, and ``rows_done`` is recorded once it is done.
        """
        self._windows = {}  # unmapped once the caller drops its views: the pages stay in the page cache only
        self.rows_done = int(stop)
        self._collect(wait=False)
        due = time.monotonic() - self._last_checkpoint >= self.checkpoint_seconds
        if not due or self._flushing is not None or self.rows_done == self.n_images:
            return  # the last rows are checkpointed by finish()
        if self.checkpoint_seconds <= 0:
            self.checkpoint()
            return
        result: dict = {}
        thread = threading.Thread(target=self._fsync_all, args=(result,), daemon=True)
        thread.start()
        self._flushing = (thread, self.rows_done, result)
        self._last_checkpoint = time.monotonic()

    def _fsync_all(self, result: dict | None = None) -> None:
        try:
            for space in self.manifest["spaces"].values():
                fd = os.open(self.dir / space["file"], os.O_RDWR)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
        except OSError as exc:
            if result is None:
                raise
            result["error"] = exc

    def _collect(self, wait: bool) -> None:
        """Record the rows of a finished background flush (raising its error, if any)."""
        if self._flushing is None:
            return
        thread, rows, result = self._flushing
        if thread.is_alive() and not wait:
            return
        thread.join()
        self._flushing = None
        if "error" in result:
            raise result["error"]
        self._record(rows)

    def _record(self, rows: int) -> None:
        self.manifest["rows_done"] = int(rows)
        _write_json(self.dir / MANIFEST, self.manifest)
        if self.on_checkpoint is not None:
            self.on_checkpoint(int(rows))

    def checkpoint(self) -> None:
        """Flush the data to disk, then record how far they go (synchronously)."""
        self._collect(wait=True)
        self._fsync_all()
        self._last_checkpoint = time.monotonic()
        self._record(self.rows_done)

    def finish(self, **fields) -> FeatureStore:
        """Mark complete (adding ``fields`` to the manifest) and move into place."""
        if self.rows_done != self.n_images:
            raise ValueError(f"only {self.rows_done} of {self.n_images} rows are written")
        self.manifest.update(normalise(fields))
        self.manifest["complete"] = True
        self.checkpoint()
        out = self.out
        for stale in out.parent.glob(f".{out.name}.old-*"):
            shutil.rmtree(stale, ignore_errors=True)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(self.dir, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(self.dir, out)
        return open_store(out)
