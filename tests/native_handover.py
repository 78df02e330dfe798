"""A small native mesh and a surface hand-over on it (the native-mesh tests' set-up).

Each hemisphere is a bumpy icosphere (left 642 vertices, right 162: native meshes differ per hemisphere), its
inflated surface the smooth sphere, its flat surface the stereographic projection of the sphere's lower cap (the
vertices below z = 0.5): the left one as a FreeSurfer binary patch, the right one as a GIFTI flat surface (its
vertices off the patch lifted off z = 0, as nilearn's are, which a reader must ignore). Surfaces are written as
FreeSurfer geometry (left, with its sulcal depth) and GIFTI (right, without).
"""
from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np

from encoding.base.tsv import write_tsv

LEVELS = {"left": 3, "right": 2}
CENTRE_X = {"left": -45.0, "right": 45.0}
RADIUS = 30.0
CAP_Z = 0.5  # the flat patch: the unit sphere below this z
ROIS = {"V1": {"left": 30, "right": 10}, "FFA": {"left": 20, "right": 8}}  # vertices per hemisphere


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """(unit vertices, outward-wound faces) of an icosahedron split ``level`` times: 10 * 4**level + 2 vertices."""
    t = (1 + 5 ** 0.5) / 2
    vertices = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
                (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    points = [np.array(v, float) / np.linalg.norm(v) for v in vertices]
    for _ in range(level):
        middle, split = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in middle:
                m = points[a] + points[b]
                points.append(m / np.linalg.norm(m))
                middle[key] = len(points) - 1
            return middle[key]

        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            split += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = split
    return np.array(points), np.array(faces, dtype=np.int32)


def hemisphere_surfaces(hemi: str) -> dict[str, np.ndarray]:
    """float32 pial, inflated, flat (x, y, z = 0 on the patch), the faces and the patch's vertices of ``hemi``."""
    unit, faces = icosphere(LEVELS[hemi])
    lon, lat = np.arctan2(unit[:, 1], unit[:, 0]), np.arcsin(unit[:, 2])
    bumps = RADIUS * (1 + 0.08 * np.sin(5 * lon) * np.cos(4 * lat))  # gyri and sulci
    centre = np.array([CENTRE_X[hemi], 0.0, 0.0])
    on_patch = unit[:, 2] < CAP_Z
    flat = np.tile([0.0, 0.0, 7.0], (len(unit), 1))  # off the patch: not drawn, z not flat
    flat[on_patch, :2] = RADIUS * unit[on_patch, :2] / (1 - unit[on_patch, 2:3])  # stereographic, from the north pole
    flat[on_patch, 2] = 0.0
    return {"pial": (centre + bumps[:, None] * unit).astype(np.float32),
            "inflated": (centre + RADIUS * unit).astype(np.float32),
            "flat": flat.astype(np.float32), "faces": faces, "patch": np.flatnonzero(on_patch)}


def write_patch(path: Path, vertices: np.ndarray, xyz: np.ndarray, border: np.ndarray) -> Path:
    """A FreeSurfer binary patch: int32 -1, the count, then per point index (1-based, -(i+1) on the border), x y z."""
    index = np.where(border, -(vertices + 1), vertices + 1)
    records = np.zeros(len(vertices), dtype=[("index", ">i4"), ("xyz", ">f4", (3,))])
    records["index"], records["xyz"] = index, xyz
    path.write_bytes(np.array([-1, len(vertices)], ">i4").tobytes() + records.tobytes())
    return path


def write_gifti_surface(path: Path, coordinates: np.ndarray, faces: np.ndarray) -> Path:
    arrays = [nib.gifti.GiftiDataArray(np.asarray(coordinates, np.float32), intent="NIFTI_INTENT_POINTSET",
                                       datatype="NIFTI_TYPE_FLOAT32"),
              nib.gifti.GiftiDataArray(np.asarray(faces, np.int32), intent="NIFTI_INTENT_TRIANGLE",
                                       datatype="NIFTI_TYPE_INT32")]
    nib.save(nib.gifti.GiftiImage(darrays=arrays), path)
    return path


def patch_faces(s: dict) -> np.ndarray:
    """The faces of ``s`` with all three corners on its patch."""
    inside = np.zeros(len(s["pial"]), bool)
    inside[s["patch"]] = True
    return s["faces"][inside[s["faces"]].all(axis=1)]


def write_mesh_files(root: Path) -> tuple[dict, dict[str, dict[str, Path]]]:
    """The two hemispheres' surfaces and their files: kind -> path per hemisphere (left FreeSurfer, right GIFTI)."""
    surfaces = {h: hemisphere_surfaces(h) for h in ("left", "right")}
    files = {"left": {}, "right": {}}
    s = surfaces["left"]
    for kind in ("pial", "inflated"):
        nib.freesurfer.write_geometry(root / f"lh.{kind}", s[kind], s["faces"])
        files["left"][kind] = root / f"lh.{kind}"
    inside = np.zeros(len(s["pial"]), bool)
    inside[s["patch"]] = True
    border = np.zeros(len(s["pial"]), bool)
    border[s["faces"][inside[s["faces"]].any(axis=1) & ~inside[s["faces"]].all(axis=1)].ravel()] = True
    files["left"]["flat"] = write_patch(root / "lh.full.flat.patch.3d", s["patch"], s["flat"][s["patch"]],
                                        border[s["patch"]])
    s["sulc"] = (RADIUS - np.linalg.norm(s["pial"] - [CENTRE_X["left"], 0, 0], axis=1)).astype(np.float32)
    nib.freesurfer.write_morph_data(root / "lh.sulc", s["sulc"])
    files["left"]["sulc"] = root / "lh.sulc"
    s = surfaces["right"]
    for kind in ("pial", "inflated"):
        files["right"][kind] = write_gifti_surface(root / f"sub-01_hemi-R_{kind}.surf.gii", s[kind], s["faces"])
    files["right"]["flat"] = write_gifti_surface(root / "sub-01_hemi-R_flat.surf.gii", s["flat"], patch_faces(s))
    return surfaces, files


def native_handover(root: Path) -> dict:
    """Mesh files, .npy betas (train 4 images x 2 repeats, test 3 x 2), order tables, stimuli, two ROI masks."""
    rng = np.random.default_rng(0)
    surfaces, mesh_files = write_mesh_files(root)
    n = {h: len(surfaces[h]["pial"]) for h in surfaces}
    betas = {split: {h: rng.standard_normal((n[h], t)).astype(np.float32) for h in n}
             for split, t in (("train", 8), ("test", 6))}
    files = {split: [] for split in betas}
    for split in betas:
        for h, prefix in (("left", "lh"), ("right", "rh")):
            np.save(root / f"{prefix}.{split}.npy", betas[split][h])
            files[split].append(root / f"{prefix}.{split}.npy")
    order = {"train": rng.permutation(np.repeat(np.arange(4), 2)), "test": rng.permutation(np.repeat(np.arange(3), 2))}
    for split in order:
        write_tsv(root / f"order_{split}.tsv", {"image": order[split]})
        np.save(root / f"stim_{split}.npy", rng.integers(0, 255, (len(set(order[split])), 8, 8, 3), dtype=np.uint8))
    rois = {}
    for h, prefix in (("left", "lh"), ("right", "rh")):
        z = surfaces[h]["inflated"][:, 2]
        lowest = np.argsort(z)  # V1 around the patch's centre (the south pole), FFA nearer its rim
        take = {"V1": lowest[:ROIS["V1"][h]],
                "FFA": rng.choice(np.flatnonzero((z > -0.2 * RADIUS) & (z < 0.2 * RADIUS)), ROIS["FFA"][h],
                                  replace=False)}
        for name, vertices in take.items():
            mask = np.zeros(n[h], np.uint8)
            mask[vertices] = 1
            np.save(root / f"{prefix}.{name}.npy", mask)
            rois.setdefault(name, {})[h] = np.sort(vertices)
    return dict(root=root, surfaces=surfaces, mesh_files=mesh_files, betas=betas, files=files, order=order, rois=rois)


def native_argv(h: dict, out: Path, **change) -> list[str]:
    """``p2v import --surface native`` of the hand-over ``h``; ``change`` replaces options (a list of words each)."""
    root = h["root"]
    args = {
        "--mesh-files": [str(p) for hemi in ("left", "right") for p in h["mesh_files"][hemi].values()],
        "--betas-train": [str(f) for f in h["files"]["train"]],
        "--betas-test": [str(f) for f in h["files"]["test"]],
        "--order-train": [str(root / "order_train.tsv")], "--order-test": [str(root / "order_test.tsv")],
        "--stimuli-train": [str(root / "stim_train.npy")], "--stimuli-test": [str(root / "stim_test.npy")],
        "--roi": [f"{name}={root / f'lh.{name}.npy'},{root / f'rh.{name}.npy'}" for name in ROIS],
        "--surface": ["native"],
    }
    args.update(change)
    words = ["import"]
    for k, v in args.items():
        words += [k, *v] if v else []
    return words + ["--out", str(out)]
