"""Folders of image files: which files count as images, in which order."""
from __future__ import annotations

from pathlib import Path

from encoding.base.errors import InputError

#: File suffixes read as images (PIL opens them all), compared lower-case.
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".gif", ".ppm", ".webp"})


def image_files(folder: Path) -> list[Path]:
    """The image files of ``folder``, sorted by name; InputError when there are none."""
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError("folder holds no images", folder)
    return files
