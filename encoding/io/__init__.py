"""Data in and out through nibabel: NIfTI volumes and GIFTI surface maps, volume and surface imports
(betas + order tables + ROI masks or labels -> a study directory), the user's own meshes, image folders.
"""
from __future__ import annotations

from .gifti import read_surface_map, write_surface_map
from .images import image_files
from .native_mesh import load_native_mesh, NativeMesh, read_native_mesh
from .nsd import import_nsd
from .nifti import load_nifti, read_volume, write_volume
from .surface import import_surface_study
from .things_fmri import import_things_fmri
from .volume import import_study

__all__ = [
    "image_files",
    "import_study",
    "import_nsd",
    "import_surface_study",
    "import_things_fmri",
    "load_native_mesh",
    "load_nifti",
    "NativeMesh",
    "read_native_mesh",
    "read_surface_map",
    "read_volume",
    "write_surface_map",
    "write_volume",
]
