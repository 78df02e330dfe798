"""Shared helpers for the benchmark scripts in ``bench/``: timing, peak memory,
the machine's measured matmul rate, and the one-line summary format.

Peak memory is the peak resident set size *above the level at the start of the
call*, sampled by a background thread (psutil): torch's CPU tensors are
invisible to ``tracemalloc`` and ``ru_maxrss`` only ever grows over a process,
so neither can compare several methods run in one process. Sampling every few
milliseconds can miss a very short spike; the figures are for comparison
between methods run the same way, not absolute.
"""
from __future__ import annotations

import ctypes
import gc
import platform
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import psutil
import torch


@dataclass
class Measurement:
    """One timed call.

    Attributes
    ----------
    seconds : float
        Wall-clock time of the call.
    cpu_seconds : float
        CPU time of the process (all threads) during the call: on a machine
        shared with other jobs, wall time also measures their load.
    peak_bytes : int
        Peak resident memory during the call, above the level at its start.
    result : Any
        What the call returned.
    """

    seconds: float
    peak_bytes: int
    result: Any
    cpu_seconds: float = float("nan")


def release_freed_memory() -> None:
    """Return freed heap memory to the OS, so the next call's RSS growth is its own.

    glibc keeps freed blocks below its (adaptive, up to 32 MiB) mmap threshold
    in the heap; without this a method run after another reuses that memory and
    looks cheaper than it is.
    """
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def measure(fn: Callable[..., Any], *args, interval_s: float = 0.002, **kwargs) -> Measurement:
    """Call ``fn(*args, **kwargs)``, timing it and sampling its peak RSS."""
    release_freed_memory()
    proc = psutil.Process()
    baseline = proc.memory_info().rss
    peak = [baseline]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            done.wait(interval_s)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        result = fn(*args, **kwargs)
    finally:
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
        done.set()
        thread.join()
    peak[0] = max(peak[0], proc.memory_info().rss)
    return Measurement(seconds=seconds, peak_bytes=peak[0] - baseline, result=result, cpu_seconds=cpu_seconds)


def matmul_rate(n: int = 4096, dtype: torch.dtype = torch.float32, device: str = "cpu", repeats: int = 3) -> float:
    """Best-of-``repeats`` FLOP/s of an ``n x n`` by ``n x n`` torch matmul."""
    gen = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=gen).to(device=device, dtype=dtype)
    b = torch.randn(n, n, generator=gen).to(device=device, dtype=dtype)
    best = float("inf")
    for _ in range(repeats + 1):  # the first call warms up the BLAS threads
        if device != "cpu":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        a @ b
        if device != "cpu":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2.0 * n**3 / best


def cpu_model() -> str:
    """The CPU model name as ``lscpu`` reports it, with the usable thread count."""
    name = platform.processor() or "unknown CPU"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                name = line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return f"{name}, {torch.get_num_threads()} torch threads"


@dataclass
class Check:
    """One figure against its target."""

    label: str
    value: float
    target: float
    higher_is_better: bool = True
    fmt: str = ".3g"

    @property
    def passed(self) -> bool:
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def __str__(self) -> str:
        sign = ">=" if self.higher_is_better else "<="
        return f"{self.label} {self.value:{self.fmt}} (target {sign} {self.target:g}) {'PASS' if self.passed else 'FAIL'}"


def summary_line(title: str, checks: list[Check], details: str = "") -> str:
    """``PASS|FAIL title: check; check; ... | details`` (FAIL when any check fails)."""
    verdict = "PASS" if all(c.passed for c in checks) else "FAIL"
    line = f"{verdict} {title}: " + "; ".join(str(c) for c in checks)
    return f"{line} | {details}" if details else line


def mib(n_bytes: float) -> str:
    return f"{n_bytes / 2**20:.0f} MiB"


def append_results(section: str, lines: list[str]) -> None:
    """Add ``lines`` at the end of the ``## section`` of bench/RESULTS.md (the section made if missing)."""
    path = Path(__file__).resolve().parent / "RESULTS.md"
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    heading, entry = f"## {section}", "\n".join(lines) + "\n"
    if heading not in text:
        text = text.rstrip("\n") + f"\n\n{heading}\n\n{entry}"
    else:
        head, rest = text.split(heading, 1)
        nxt = rest.find("\n## ")
        section_text, tail = (rest, "") if nxt < 0 else (rest[:nxt], rest[nxt:])
        text = head + heading + section_text.rstrip("\n") + "\n\n" + entry + tail
    path.write_text(text)


def random_square_crops(photos: list, n: int, seed: int = 0):
    """``n`` random square crops (a third to all of the shorter side) of ``photos`` in turn: (i, uint8 crop)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    for i in range(n):
        photo = photos[i % len(photos)]
        h, w = photo.shape[:2]
        side = int(rng.integers(min(h, w) // 3, min(h, w) + 1))
        top, left = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        yield i, np.ascontiguousarray(photo[top : top + side, left : left + side])
