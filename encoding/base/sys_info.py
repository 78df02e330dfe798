"""``p2v info``: what a bug report needs, and what the package will do on this machine.

Versions (the package, its dependencies, the optional peers), the Python and
the platform, the CPU (model, the instruction sets that decide a fast path,
torch's kernel level, oneDNN and BLAS), threads, CUDA and MPS devices, and the
fast path each stage takes (:func:`encoding.base.hardware.fast_path`). Modelled on
MNE's ``mne sys_info`` and ``torch.utils.collect_env``. Nothing here needs an
optional package: a missing one is reported as missing.
"""
from __future__ import annotations

import platform
import re
import sys
from importlib.metadata import PackageNotFoundError, version
from importlib.util import find_spec

import numpy as np

REQUIRED = ("numpy", "scipy", "scikit-learn", "torch", "torchvision", "nibabel", "matplotlib", "tqdm", "scikit-image")
# distribution name -> module that must import: the Dask engine, the benchmarks' peers, the brain figures
OPTIONAL = {"dask": "dask", "distributed": "distributed", "himalaya": "himalaya", "pymoten": "moten",
            "nilearn": "nilearn", "psutil": "psutil"}


def _package_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def versions() -> dict:
    """The versions a result depends on, as ``fit.json`` and a feature store's manifest record them."""
    import scipy
    import torch
    import torchvision

    return {"pixels2voxels": _package_version("pixels2voxels") or "unknown", "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "torch": torch.__version__,
            "torchvision": torchvision.__version__, "platform": platform.platform()}


def _importable(module: str) -> bool:
    try:
        return find_spec(module) is not None
    except (ImportError, ValueError):  # a module blocked or half-installed
        return False


def _stage_fast_paths(device: str = "cpu") -> dict[str, dict]:
    """The dtype and layout each stage computes in on ``device``, as the code will choose it."""
    from .hardware import fast_path, gabor_fast_path

    fast = fast_path(device, fast=True)
    return {
        "extraction (p2v extract --fast)": fast.to_dict(),
        "egomotion / slowness pretraining and finetuning (default)": fast.to_dict(),
        "gabor (p2v extract --model gabor --fast)": gabor_fast_path(device, fast=True).to_dict(),
        "tuning (recomputes a --fast store)": fast.to_dict(),
        "ridge (p2v fit)": {"dtype": "float32", "channels_last": False,
                            "reason": "float32 matmuls and float64 eigendecompositions on every device",
                            "cv_path": _cv_path_rule()},
    }


def _cv_path_rule() -> str:
    from encoding.ridge.bases import IDENTITY_MIN_ROWS, IDENTITY_VOXELS_PER_ROW

    return (f"auto: identity (one eigendecomposition per space) for n >= {IDENTITY_MIN_ROWS} training rows and "
            f"at most {IDENTITY_VOXELS_PER_ROW} voxels per row, else one per fold")


def _blas() -> list[str]:
    out = []
    try:
        from threadpoolctl import threadpool_info

        for lib in threadpool_info():
            arch = f", {lib['architecture']}" if lib.get("architecture") else ""
            version = f" {lib['version']}" if lib.get("version") else ""
            out.append(f"{lib['internal_api']}{version} ({lib['prefix']}, {lib['num_threads']} threads{arch})")
    except ImportError:
        out.append("threadpoolctl not importable")
    return out


def collect(device: str = "cpu") -> dict:
    """Everything ``p2v info`` prints, as a dict (JSON-ready)."""
    import torch

    from .hardware import capabilities, thread_settings

    config = torch.__config__.show()
    onednn = re.search(r"MKL-DNN (v[\d.]+)", config)
    blas = re.search(r"BLAS_INFO=(\w+)", config)
    cuda = []
    if torch.cuda.is_available():
        for i in range(torch.cuda.device_count()):
            cuda.append(capabilities(f"cuda:{i}").to_dict())
    return {
        "pixels2voxels": _package_version("pixels2voxels"),
        "python": f"{platform.python_implementation()} {platform.python_version()} ({sys.executable})",
        "platform": platform.platform(),
        "dependencies": {name: _package_version(name) for name in REQUIRED},
        "optional": {name: _package_version(name) if _importable(module) else None for name, module in OPTIONAL.items()},
        "cpu": capabilities("cpu").to_dict(),
        "torch": {"version": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                  "onednn": onednn.group(1) if onednn else None, "blas": blas.group(1) if blas else None,
                  "cuda_build": torch.version.cuda, "mps_available": bool(torch.backends.mps.is_available())},
        "numpy_blas": _blas(),
        "threads": thread_settings(),
        "cuda_devices": cuda,
        "fast_paths": {device: _stage_fast_paths(device)},
    }


def format_info(info: dict) -> str:
    """The report as aligned text, one fact a line."""
    lines = [f"pixels2voxels {info['pixels2voxels']}", f"python       {info['python']}",
             f"platform     {info['platform']}", "", "dependencies"]
    lines += [f"  {k:<14} {v or 'MISSING'}" for k, v in info["dependencies"].items()]
    lines += ["optional"] + [f"  {k:<14} {v or 'not installed'}" for k, v in info["optional"].items()]
    cpu, t = info["cpu"], info["torch"]
    lines += ["", f"cpu          {cpu['name']}",
              f"  flags      {' '.join(cpu['flags']) or '(not reported)'}",
              f"  native     bfloat16 {'yes' if cpu['native_bf16'] else 'no'}, float16 {'yes' if cpu['native_fp16'] else 'no'}"
              f" (oneDNN); channels_last convolutions {'yes' if cpu['channels_last'] else 'no'}",
              f"torch        {t['version']}, CPU kernels {t['cpu_capability']}, oneDNN {t['onednn']}, BLAS {t['blas']}, "
              f"CUDA build {t['cuda_build']}, MPS {'available' if t['mps_available'] else 'no'}",
              f"numpy BLAS   {'; '.join(info['numpy_blas'])}"]
    th = info["threads"]
    env = ", ".join(f"{k}={v}" for k, v in th["environment"].items()) or "none set"
    lines += [f"threads      torch {th['torch_threads']} (interop {th['torch_interop_threads']}), "
              f"{th['cpu_count']} CPUs, {th['affinity']} usable; environment: {env}"]
    if info["cuda_devices"]:
        lines += [f"cuda         {d['device']}: {d['name']} ({d['kernels']}), bfloat16 {'yes' if d['native_bf16'] else 'no'}"
                  for d in info["cuda_devices"]]
    else:
        lines += ["cuda         no CUDA device"]
    for device, stages in info["fast_paths"].items():
        lines += ["", f"fast paths on {device}"]
        lines += [f"  {stage}: {p['dtype']}{' + channels_last' if p['channels_last'] else ''} ({p['reason']})"
                  for stage, p in stages.items()]
    return "\n".join(lines)
