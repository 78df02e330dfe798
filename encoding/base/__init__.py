"""What every job of the library leans on: the one-line error, atomic outputs, tab-separated tables,
strict JSON, what the machine does natively, and the versions a bug report needs.
"""
from __future__ import annotations

from .atomic import atomic_directory, atomic_file, resumable_directory
from .errors import InputError
from .hardware import capabilities, DeviceCapabilities, fast_path, FastPath, resolve_device
from .strict_json import jsonable
from .sys_info import collect, format_info, versions
from .tsv import read_tsv, write_tsv

__all__ = [
    "atomic_directory",
    "atomic_file",
    "capabilities",
    "collect",
    "DeviceCapabilities",
    "fast_path",
    "FastPath",
    "format_info",
    "InputError",
    "jsonable",
    "read_tsv",
    "resolve_device",
    "resumable_directory",
    "versions",
    "write_tsv",
]
