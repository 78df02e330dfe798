"""Pairs per second of a long pretraining, held against what the bench measured on the same kind of CPU.

A 5M-pair run takes hours; a run that slows down should say so, and why, in its own log rather than leave the
reader to guess from the total. At every checkpoint :class:`ThroughputLog` writes the rate since the last one
and, when it is more than a third below the bench's rate for this CPU and precision
(:data:`BENCH_DIGIT_RATES`), the reasons it can see (:func:`slow_reasons`): other jobs on the CPUs (load
average, the share of its threads' CPU time the process got), a slower path than the CPU's fast one, a
clock below the CPU's maximum.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from encoding.base.hardware import cpu_flags

#: ``bench/bench_egomotion.py``'s digit-step rates (pairs/s, 2 torch threads, nothing else running), by CPU kind
#: and precision (dtype, channels_last). The kinds are :func:`cpu_kind`'s.
BENCH_DIGIT_RATES: dict[tuple[str, str, bool], float] = {
    ("avx2", "float32", True): 139.9,  # AMD EPYC Zen 3 (bench/RESULTS.md, sixth session)
    ("avx2", "float32", False): 116.6,
    ("avx512_bf16", "bfloat16", True): 264.6,  # AMD EPYC Zen 4 (issue 27's measurement)
    ("avx512_bf16", "float32", True): 125.3,
    ("avx512_bf16", "float32", False): 108.7,
}
#: The bench's set-up: the rates above hold for this batch (the seed's) and this many torch threads.
BENCH_BATCH, BENCH_THREADS = 125, 2
#: A run below this share of the bench's rate says why.
SLOW_SHARE = 2 / 3


def cpu_kind(flags: set[str]) -> str:
    """``amx``, ``avx512_bf16``, ``avx512`` or ``avx2``: what decides the digit step's fast path."""
    if "amx_bf16" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    if "avx512f" in flags:
        return "avx512"
    return "avx2"


def _expected_rate(kind: str, dtype: str, channels_last: bool) -> float | None:
    """The bench's digit rate for this CPU kind and precision, or None where it was never measured."""
    return BENCH_DIGIT_RATES.get((kind, dtype, channels_last))


def slow_reasons(rate: float, expected: float, cpu_share: float, load: float, n_cpus: int, threads: int,
                 fast_dtype: str, dtype: str, mhz: float | None, max_mhz: float | None) -> list[str]:
    """Why a run at ``rate`` pairs/s falls below ``expected``, as far as it can be seen (pure).

    ``cpu_share``: the process's CPU seconds per wall second over the window, divided by its ``threads``;
    ``load``: the 1-minute load average; ``fast_dtype``: the dtype the CPU's fast path would take.
    """
    reasons = []
    if cpu_share < 0.85:
        reasons.append(f"another job beside it: the run got {100 * cpu_share:.0f}% of its {threads} threads' CPU time")
    if load > n_cpus + 0.5:
        reasons.append(f"load average {load:.1f} on {n_cpus} CPUs")
    if dtype != fast_dtype:
        reasons.append(f"a slow path taken: {dtype} where this CPU's fast path is {fast_dtype}")
    if mhz and max_mhz and mhz < 0.85 * max_mhz:
        reasons.append(f"clock {mhz:.0f} MHz, below the CPU's {max_mhz:.0f} MHz (thermal or power capping)")
    return reasons or [f"none seen (CPU share {100 * cpu_share:.0f}%, load {load:.1f} on {n_cpus} CPUs)"]


def _clock_mhz() -> tuple[float | None, float | None]:
    """Current and maximum clock of CPU 0, where the kernel exposes them."""
    base = Path("/sys/devices/system/cpu/cpu0/cpufreq")
    try:
        return int((base / "scaling_cur_freq").read_text()) / 1000, int((base / "cpuinfo_max_freq").read_text()) / 1000
    except (OSError, ValueError):
        return None, None


@dataclass
class ThroughputLog:
    """Called at each checkpoint with the iteration reached: one line of pairs/s since the previous call.

    The first window starts at :meth:`start` (the training loop calls it with the iteration it starts or
    resumes from).
    """

    pairs_per_iteration: int
    dtype: str
    channels_last: bool
    threads: int
    say: Callable[[str], None] = print
    kind: str = field(init=False)
    expected: float | None = field(init=False)
    _last: tuple[int, float, float] = field(init=False)

    def __post_init__(self) -> None:
        self.kind = cpu_kind(set(cpu_flags()))
        same_setup = (self.pairs_per_iteration, self.threads) == (BENCH_BATCH, BENCH_THREADS)
        self.expected = _expected_rate(self.kind, self.dtype, self.channels_last) if same_setup else None
        self.start(0)

    def start(self, iteration: int) -> None:
        self._last = (iteration, time.perf_counter(), time.process_time())

    def __call__(self, iteration: int) -> float:
        it0, wall0, cpu0 = self._last
        wall, cpu = time.perf_counter(), time.process_time()
        self._last = (iteration, wall, cpu)
        seconds = max(wall - wall0, 1e-9)
        rate = (iteration - it0) * self.pairs_per_iteration / seconds
        line = (f"throughput: {iteration * self.pairs_per_iteration:,} pairs, {rate:.1f} pairs/s over the last "
                f"{seconds:.0f} s ({self.dtype}{' + channels_last' if self.channels_last else ''}, {self.kind}")
        if self.expected is None:
            line += f"; no bench rate for this CPU, precision, batch and {self.threads} threads)"
        else:
            line += f"; bench {self.expected:.1f} pairs/s)"
            if rate < SLOW_SHARE * self.expected:
                fast = "bfloat16" if self.kind in ("avx512_bf16", "amx") else "float32"
                reasons = slow_reasons(rate, self.expected, (cpu - cpu0) / seconds / max(self.threads, 1),
                                       os.getloadavg()[0], os.cpu_count() or 1, self.threads, fast, self.dtype,
                                       *_clock_mhz())
                line += f"; below the bench by more than a third: {'; '.join(reasons)}"
        self.say(line)
        return rate
