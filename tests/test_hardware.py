"""encoding.base.hardware: one rule for every fast path, devices that are not there, and `p2v info`."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from dataclasses import replace

import pytest
import torch

from encoding.base import hardware
from p2v.cli import main
from encoding.base.errors import InputError
from encoding.base.hardware import DeviceCapabilities, FastPath, fast_path, gabor_fast_path, resolve_device

AVX2 = DeviceCapabilities("cpu", "AMD EPYC", "AVX2", native_bf16=False, native_fp16=False, channels_last=True,
                          threads=2, flags=("avx2", "fma"))
AMX = replace(AVX2, name="Intel Xeon", kernels="AVX512", native_bf16=True, native_fp16=True,
              flags=("avx512f", "avx512_bf16", "amx_bf16"))
ARM = replace(AVX2, name="Neoverse", kernels="DEFAULT", channels_last=False, flags=("asimd",))


@pytest.fixture
def cpu_is(monkeypatch):
    """Pretend the CPU is one of the above (capabilities() is what every fast path asks)."""
    def pretend(caps: DeviceCapabilities):
        monkeypatch.setattr(hardware, "capabilities", lambda device="cpu": caps)
    return pretend


def test_fast_path_takes_bf16_only_where_it_is_native(cpu_is):
    cpu_is(AVX2)
    path = fast_path("cpu")
    assert (path.dtype, path.channels_last) == ("float32", True) and "emulated" in path.reason
    assert gabor_fast_path("cpu").dtype == "float32"
    cpu_is(AMX)
    assert (fast_path("cpu").dtype, fast_path("cpu").channels_last) == ("bfloat16", True)
    assert "amx_bf16" in fast_path("cpu").reason and gabor_fast_path("cpu").dtype == "bfloat16"
    cpu_is(ARM)
    assert (fast_path("cpu").dtype, fast_path("cpu").channels_last) == ("float32", False)


def test_fast_off_and_forced_dtypes(cpu_is):
    cpu_is(AVX2)
    assert fast_path("cpu", fast=False) == FastPath("float32", False, "fast path off")
    forced = fast_path("cpu", fast=False, dtype="bfloat16")  # a forced dtype is used, native or not
    assert forced.dtype == "bfloat16" and "emulated" in forced.reason
    cpu_is(AMX)
    assert fast_path("cpu", dtype="float32").dtype == "float32"
    assert "emulated" not in fast_path("cpu", dtype="bfloat16").reason
    with pytest.raises(InputError, match="unknown dtype"):
        fast_path("cpu", dtype="int8")


def test_this_machine_answers_as_oneDNN_does():
    caps = hardware.capabilities("cpu")
    assert caps.native_bf16 == bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert caps.kernels == torch.backends.cpu.get_cpu_capability()
    assert fast_path("cpu").dtype == ("bfloat16" if caps.native_bf16 else "float32")


@pytest.mark.parametrize("device", ["cuda", "cuda:3", "mps", "tpu", "cpu:x"])
def test_a_device_that_is_not_here_is_one_input_error(device):
    if device == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    if device == "mps" and torch.backends.mps.is_available():
        pytest.skip("this machine has MPS")
    if device == "cuda:3" and torch.cuda.device_count() > 3:
        pytest.skip("this machine has four GPUs")
    with pytest.raises(InputError) as info:
        resolve_device(device)
    assert "\n" not in str(info.value) and repr(device) in str(info.value)
    assert resolve_device("cpu") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cli_refuses_a_missing_gpu_before_any_work(tiny_job, tmp_path, capsys):
    out = tmp_path / "FIT"
    args = ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.categories), "--out", str(out)]
    assert main(args + ["--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no CUDA GPU" in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
    assert main(["egomotion", "pretrain", "--device", "cuda:1", "--out", str(tmp_path / "P")]) == 2
    assert not (tmp_path / "P").exists()


def test_egomotion_says_which_precision_it_took(cpu_is, tmp_path, capsys):
    cpu_is(AVX2)
    args = ["egomotion", "pretrain", "--iterations", "2", "--batch-size", "4", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "A")]) == 0
    printed = capsys.readouterr().out
    assert "precision: float32 + channels_last (no native bfloat16" in printed
    recorded = json.loads((tmp_path / "A" / "egomotion" / "pretrain.json").read_text())["config"]["precision"]
    assert recorded["dtype"] == "float32" and recorded["channels_last"] is True
    cpu_is(AMX)
    assert main(args + ["--out", str(tmp_path / "B")]) == 0
    assert "precision: bfloat16 + channels_last (native bfloat16" in capsys.readouterr().out
    assert main(args + ["--no-fast", "--out", str(tmp_path / "C")]) == 0
    assert "precision: float32 (fast path off)" in capsys.readouterr().out


# `p2v info` in a fresh interpreter where the optional packages cannot be imported.
_BLOCKED_INFO = textwrap.dedent(
    """
    import importlib.abc, sys
    BLOCKED = {"dask", "distributed", "himalaya", "moten", "nilearn", "psutil"}

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked: {name}")

    sys.meta_path.insert(0, Block())
    from p2v.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def test_info_runs_without_optional_packages_and_reports_the_decision():
    text = subprocess.run([sys.executable, "-c", _BLOCKED_INFO, "info"], capture_output=True, text=True, timeout=120)
    assert text.returncode == 0, text.stderr
    out = text.stdout
    for name in ("dask", "himalaya", "pymoten", "nilearn"):
        assert f"  {name:<14} not installed" in out  # blocked counts as missing
    expected = fast_path("cpu")  # what extraction and egomotion will take here
    assert f"extraction (p2v extract --fast): {expected.dtype}{' + channels_last' if expected.channels_last else ''}" in out
    assert f"torch        {torch.__version__}, CPU kernels {torch.backends.cpu.get_cpu_capability()}" in out
    as_json = subprocess.run([sys.executable, "-c", _BLOCKED_INFO, "info", "--json"], capture_output=True, text=True,
                             timeout=120)
    info = json.loads(as_json.stdout)
    assert info["fast_paths"]["cpu"]["extraction (p2v extract --fast)"] == expected.to_dict()
    assert info["cpu"]["native_bf16"] == hardware.capabilities("cpu").native_bf16
    assert info["optional"]["dask"] is None and info["dependencies"]["torch"] is not None
