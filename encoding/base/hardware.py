"""What a device does natively, asked once per process, and the fast path each stage takes.

Every stage with a ``fast`` option (feature extraction, egomotion and slowness
training and finetuning, Gabor, tuning) asks :func:`fast_path`, so one rule
decides the dtype everywhere:

- CUDA: float16 autocast (cuDNN's tensor-core path), channels_last;
- a CPU whose oneDNN runs bfloat16 natively (AVX512-BF16 or AMX): bfloat16
  autocast, channels_last;
- any other CPU (AVX2-only x86, most ARM): float32. bfloat16 there is emulated,
  measured at well under 1 GFLOP/s against ~80 GFLOP/s in float32 on an AMD
  EPYC (Zen 3, AVX2), so it would be an 18x slow-down, not a fast path.
  channels_last float32 is kept where oneDNN runs the convolutions (x86),
  measured no slower there (``bench/bench_egomotion.py``).

A user can force the dtype (``dtype="bfloat16"`` etc.); the decision and its
reason go into the output and into what is written (:meth:`FastPath.to_dict`).
:func:`resolve_device` turns a device that is not there into one
:class:`~encoding.base.errors.InputError` line before any work starts.

The answers are cached per device (they are facts of the process's hardware,
not state a caller can change); torch is imported only when asked.
"""
from __future__ import annotations

import functools
import os
import platform
from dataclasses import asdict, dataclass
from pathlib import Path

from .errors import InputError

DTYPES = ("float32", "bfloat16", "float16")

# Instruction-set flags that decide a fast path or explain a result, as /proc/cpuinfo names them.
_CPU_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
              "amx_tile", "amx_bf16", "amx_int8", "amx_fp16", "asimd", "fphp", "bf16", "sve", "sve2")


def resolve_device(device) -> "torch.device":
    """``device`` as a ``torch.device`` that exists here, or an InputError saying what does.

    ``cuda`` on a machine without a GPU, ``cuda:3`` on a one-GPU machine and
    ``mps`` off Apple silicon are refused in one line, before any work.
    """
    import torch

    try:
        d = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"unknown device {device!r} (use cpu, cuda, cuda:N or mps)") from None
    if d.type == "cpu":
        return d
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"device {device!r}: torch sees no CUDA GPU here (torch {torch.__version__}); use --device cpu")
        count = torch.cuda.device_count()
        if d.index is not None and d.index >= count:
            raise InputError(f"device {device!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
        return d
    if d.type == "mps":
        if not torch.backends.mps.is_available():
            raise InputError(f"device {device!r}: Apple's MPS backend is not available here; use --device cpu")
        return d
    raise InputError(f"device {device!r} is not supported (use cpu, cuda, cuda:N or mps)")


@dataclass(frozen=True)
class DeviceCapabilities:
    """What one device runs natively, as torch and its kernels report it."""

    device: str
    name: str  # CPU model or GPU name
    kernels: str  # torch's CPU kernel level (AVX512, AVX2, DEFAULT, ...) or the GPU's compute capability
    native_bf16: bool  # bfloat16 matmul and convolution in hardware
    native_fp16: bool  # float16 matmul and convolution in hardware
    channels_last: bool  # convolutions have a channels_last kernel (oneDNN, cuDNN) that is no slower
    threads: int
    flags: tuple[str, ...] = ()  # the CPU's instruction-set flags that matter here

    def to_dict(self) -> dict:
        return {**asdict(self), "flags": list(self.flags)}


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024 if sys.platform == "darwin" else 1024)


def resident_mib() -> float | None:
    """This process's resident memory now, MiB (Linux's /proc/self/statm; None where there is none)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def total_memory_mib() -> float | None:
    """The machine's physical memory, MiB (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (ValueError, OSError, AttributeError):
        return None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, sysctl-free fallback elsewhere)."""
    info = _cpuinfo()
    for key in ("model name", "Model", "Hardware", "cpu model"):
        if key in info:
            return info[key]
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_flags() -> tuple[str, ...]:
    """The instruction-set flags of :data:`_CPU_FLAGS` this CPU reports (Linux; empty elsewhere)."""
    info = _cpuinfo()
    reported = set((info.get("flags") or info.get("Features") or "").split())
    return tuple(f for f in _CPU_FLAGS if f in reported)


@functools.cache
def _cpuinfo() -> dict[str, str]:
    path = Path("/proc/cpuinfo")
    if not path.is_file():
        return {}
    info: dict[str, str] = {}
    for line in path.read_text(errors="replace").splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() not in info:  # the first processor's entry
            info[key.strip()] = value.strip()
    return info


@functools.cache
def capabilities(device: str = "cpu") -> DeviceCapabilities:
    """What ``device`` does natively, asked once per process and device."""
    import torch

    d = resolve_device(device)
    if d.type == "cuda":
        index = d.index if d.index is not None else torch.cuda.current_device()
        major, minor = torch.cuda.get_device_capability(index)
        return DeviceCapabilities(
            device=str(d), name=torch.cuda.get_device_name(index), kernels=f"sm_{major}{minor}",
            native_bf16=bool(torch.cuda.is_bf16_supported()), native_fp16=major >= 6,  # Pascal's fp16 math
            channels_last=major >= 7, threads=torch.get_num_threads(),  # tensor cores want NHWC
        )
    if d.type == "mps":
        return DeviceCapabilities(device="mps", name=f"Apple {platform.machine()}", kernels="mps", native_bf16=False,
                                  native_fp16=True, channels_last=False, threads=torch.get_num_threads())
    return DeviceCapabilities(
        device="cpu", name=cpu_model(), kernels=torch.backends.cpu.get_cpu_capability(),
        native_bf16=_onednn_says("_is_mkldnn_bf16_supported"), native_fp16=_onednn_says("_is_mkldnn_fp16_supported"),
        # oneDNN's x86 convolutions have blocked NHWC kernels; elsewhere NCHW is the tuned layout.
        channels_last=torch.backends.mkldnn.is_available() and platform.machine().lower() in ("x86_64", "amd64"),
        threads=torch.get_num_threads(), flags=cpu_flags(),
    )


def _onednn_says(query: str) -> bool:
    """oneDNN's own answer (it honours ONEDNN_MAX_CPU_ISA); False where this torch lacks the query."""
    import torch

    try:
        return bool(getattr(torch.ops.mkldnn, query)())
    except (AttributeError, RuntimeError):
        return False


@dataclass(frozen=True)
class FastPath:
    """The dtype and layout a stage computes in, and why."""

    dtype: str  # "float32", "bfloat16" or "float16"
    channels_last: bool
    reason: str

    @property
    def reduced(self) -> bool:
        """Whether the stage runs under autocast in a 16-bit dtype."""
        return self.dtype != "float32"

    @property
    def torch_dtype(self) -> "torch.dtype":
        import torch

        return getattr(torch, self.dtype)

    def describe(self) -> str:
        return f"{self.dtype}{' + channels_last' if self.channels_last else ''} ({self.reason})"

    def to_dict(self) -> dict:
        return asdict(self)


EXACT = FastPath("float32", False, "fast path off")


def fast_path(device="cpu", fast: bool = True, dtype: str | None = None) -> FastPath:
    """How a stage with a ``fast`` option runs on ``device``.

    ``dtype`` forces the compute dtype (``"float32"``, ``"bfloat16"`` or
    ``"float16"``), whatever the hardware; otherwise ``fast=False`` is plain
    float32 and ``fast=True`` follows the rule in the module docstring.
    """
    if dtype is not None and dtype not in DTYPES:
        raise InputError(f"unknown dtype {dtype!r} (choose from {', '.join(DTYPES)})")
    if not fast and dtype is None:
        return EXACT
    caps = capabilities(str(device))
    layout = caps.channels_last
    if dtype is not None:
        native = {"float32": True, "bfloat16": caps.native_bf16, "float16": caps.native_fp16}[dtype]
        return FastPath(dtype, layout, f"forced{'' if native else f'; not native on {caps.name}, emulated and slow'}")
    if caps.device.startswith("cuda"):
        return FastPath("float16", layout, f"{caps.name} ({caps.kernels}) has float16 tensor cores")
    if caps.device == "cpu" and caps.native_bf16:
        return FastPath("bfloat16", layout, f"native bfloat16 on {caps.name} ({_bf16_units(caps)})")
    why = f"no native bfloat16 on {caps.name} (torch kernels {caps.kernels}): bfloat16 would be emulated"
    return FastPath("float32", layout, why)


def gabor_fast_path(device="cpu", fast: bool = True, dtype: str | None = None) -> FastPath:
    """The Gabor pyramid's: its projection is a matmul with a bfloat16 path only (no layout to change).

    bfloat16 where :func:`fast_path` picks it (or it is forced), float32 otherwise.
    """
    path = fast_path(device, fast, dtype)
    if path.dtype == "bfloat16":
        return FastPath("bfloat16", False, path.reason)
    if path.reduced:
        return FastPath("float32", False, f"the Gabor projection has no {path.dtype} path")
    return FastPath("float32", False, path.reason)


def _bf16_units(caps: DeviceCapabilities) -> str:
    units = [f for f in ("amx_bf16", "avx512_bf16") if f in caps.flags]
    return "/".join(units) if units else "oneDNN reports it"


def thread_settings() -> dict:
    """The thread counts and the environment variables that set them."""
    import torch

    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "ATEN_CPU_CAPABILITY",
             "ONEDNN_MAX_CPU_ISA", "OPENBLAS_CORETYPE")
    return {
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "environment": {k: os.environ[k] for k in names if k in os.environ},
    }
