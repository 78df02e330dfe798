"""``p2v import --surface``: GIFTI / MGH / npy betas and .label / .annot ROIs in, exactly, on a template or a native
mesh; bad hand-overs refused in one line before any beta is read."""
from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

import encoding.io.surface
from encoding.base.errors import InputError
from encoding.io.native_mesh import load_native_mesh
from encoding.study import load_study
from encoding.surface import HEMI_GAP
from encoding.base.tsv import write_tsv
from native_handover import native_argv, native_handover, patch_faces, write_gifti_surface, write_patch
from p2v.cli import main

pytest.importorskip("nilearn")  # the flat positions come from nilearn's fsaverage5

N = 10242


def write_label(path: Path, vertices) -> Path:
    """A FreeSurfer .label file (ASCII: comment, count, then vertex x y z value per line)."""
    lines = ["#!ascii label, from the tests", str(len(vertices))]
    lines += [f"{v} 0.000 0.000 0.000 0.000" for v in vertices]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_gifti_betas(path: Path, data: np.ndarray) -> Path:
    arrays = [nib.gifti.GiftiDataArray(np.ascontiguousarray(c, dtype=np.float32), datatype="NIFTI_TYPE_FLOAT32")
              for c in data.T]
    nib.save(nib.gifti.GiftiImage(darrays=arrays), path)
    return path


def write_mgh(path: Path, data: np.ndarray) -> Path:
    nib.save(nib.MGHImage(data.astype(np.float32)[:, None, None, :], np.eye(4)), path)
    return path


@pytest.fixture
def handover(tmp_path):
    """Train: 4 images x 2 repeats (left GIFTI, right MGZ); test: 3 images x 2 repeats (.npy both); V1 as .label
    files, FFA as .annot labels."""
    rng = np.random.default_rng(0)
    betas = {split: {h: rng.standard_normal((N, t)).astype(np.float32) for h in ("left", "right")}
             for split, t in (("train", 8), ("test", 6))}
    p = {"train": [write_gifti_betas(tmp_path / "lh.train.func.gii", betas["train"]["left"]),
                   write_mgh(tmp_path / "rh.train.mgz", betas["train"]["right"])],
         "test": []}
    for h, prefix in (("left", "lh"), ("right", "rh")):
        np.save(tmp_path / f"{prefix}.test.npy", betas["test"][h])
        p["test"].append(tmp_path / f"{prefix}.test.npy")
    order = {"train": rng.permutation(np.repeat(np.arange(4), 2)), "test": rng.permutation(np.repeat(np.arange(3), 2))}
    for split in order:
        write_tsv(tmp_path / f"order_{split}.tsv", {"image": order[split]})
        np.save(tmp_path / f"stim_{split}.npy", rng.integers(0, 255, (len(set(order[split])), 8, 8, 3), dtype=np.uint8))
    v1 = {"left": np.array([5, 17, 200, 3000]), "right": np.array([9, 10, 11])}
    labels = {h: np.zeros(N, np.int32) for h in ("left", "right")}
    ffa = {"left": np.array([40, 41, 9000]), "right": np.array([7000, 7001])}
    for h, prefix in (("left", "lh"), ("right", "rh")):
        write_label(tmp_path / f"{prefix}.V1.label", v1[h])
        labels[h][ffa[h]] = 1
        ctab = np.array([[25, 25, 25, 0, 0], [200, 30, 30, 0, 0]])
        nib.freesurfer.write_annot(tmp_path / f"{prefix}.rois.annot", labels[h], ctab, [b"unknown", b"FFA"])
    return dict(root=tmp_path, betas=betas, files=p, order=order, v1=v1, ffa=ffa)


def argv(h, out, **change):
    root = h["root"]
    args = {
        "--betas-train": [str(f) for f in h["files"]["train"]],
        "--betas-test": [str(f) for f in h["files"]["test"]],
        "--order-train": [str(root / "order_train.tsv")], "--order-test": [str(root / "order_test.tsv")],
        "--stimuli-train": [str(root / "stim_train.npy")], "--stimuli-test": [str(root / "stim_test.npy")],
        "--roi": [f"V1={root / 'lh.V1.label'},{root / 'rh.V1.label'}",
                  f"FFA={root / 'lh.rois.annot'}:FFA,{root / 'rh.rois.annot'}:FFA"],
    }
    args.update(change)
    out_args = ["import", "--surface", "fsaverage5"]
    for k, v in args.items():
        out_args += [k, *v]
    return out_args + ["--out", str(out)]


def test_surface_import_round_trip_is_exact(handover):
    h = handover
    assert main(argv(h, h["root"] / "S")) == 0
    study = load_study(h["root"] / "S")
    assert study.mesh == "fsaverage5" and study.rois == ["V1", "FFA"]
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    for side in ("left", "right"):  # each label file's vertices are exactly that ROI
        np.testing.assert_array_equal(np.sort(vertex[(hemi == side) & (study.roi == "V1")]), np.sort(h["v1"][side]))
        np.testing.assert_array_equal(np.sort(vertex[(hemi == side) & (study.roi == "FFA")]), np.sort(h["ffa"][side]))
    for split, resp in (("train", study.responses_train), ("test", study.responses_test)):
        order = h["order"][split]
        assert resp.shape == (2, len(set(order)), study.n_voxels)
        for n in range(resp.shape[1]):
            volumes = np.flatnonzero(order == n)  # presentations of image n, in volume order
            for r, t in enumerate(volumes):
                want = np.array([h["betas"][split][s][v, t] for s, v in zip(hemi, vertex)])
                np.testing.assert_array_equal(resp[r, n], want)


def _bad_npy(h, rows):
    path = h["root"] / "lh.bad.npy"
    np.save(path, np.zeros((rows, 6), np.float32))
    return [str(path), str(h["files"]["test"][1])]


@pytest.mark.parametrize("bad, expect", [
    ("vertex count", "has 10000 vertices, the left hemisphere of fsaverage5 has 10242"),
    ("no right hemisphere", "no right-hemisphere test betas"),
    ("presentations differ", "the left hemisphere has 5 presentations, the right 6"),
    ("label out of range", "fall outside the left hemisphere's 0..10241"),
    ("overlap", "ROI FFA overlaps ROI V1"),
    ("order length", "has 7 presentation rows but the train betas hold 8 volumes"),
    ("annot label", "has no label 'PPA'"),
    ("no hemisphere in the name", "cannot tell the hemisphere from the file name"),
])
def test_bad_surface_hand_over_is_refused_before_any_beta_is_read(handover, monkeypatch, capsys, bad, expect):
    h = handover
    root = h["root"]
    change = {}
    if bad == "vertex count":
        change["--betas-test"] = _bad_npy(h, 10000)
    elif bad == "no right hemisphere":
        change["--betas-test"] = [str(h["files"]["test"][0])]
    elif bad == "presentations differ":
        np.save(root / "lh.short.npy", np.zeros((N, 5), np.float32))
        change["--betas-test"] = [str(root / "lh.short.npy"), str(h["files"]["test"][1])]
    elif bad == "label out of range":
        write_label(root / "lh.V1.label", [3, N])
    elif bad == "overlap":
        write_label(root / "lh.V1.label", [40, 41])  # FFA's vertices
    elif bad == "order length":
        write_tsv(root / "order_train.tsv", {"image": h["order"]["train"][:-1]})
    elif bad == "annot label":
        change["--roi"] = [f"PPA={root / 'lh.rois.annot'}:PPA"]
    else:
        (root / "test_left.npy").write_bytes((root / "lh.test.npy").read_bytes())
        change["--betas-test"] = [str(root / "test_left.npy"), str(h["files"]["test"][1])]
    assert_refused_before_betas(argv(h, root / "S", **change), root, expect, monkeypatch, capsys)


def assert_refused_before_betas(words, root, expect, monkeypatch, capsys):
    """``p2v`` with ``words`` exits 2 with one line holding ``expect``, no beta read, nothing written in ``root``."""

    def no_betas(*args, **kwargs):
        raise AssertionError("a beta was read before the inputs were checked")

    monkeypatch.setattr(encoding.io.surface, "read_betas", no_betas)
    before = sorted(p.name for p in root.iterdir())
    assert main(words) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and expect in err and "AssertionError" not in err, err
    assert sorted(p.name for p in root.iterdir()) == before  # nothing written


def test_a_gifti_of_one_2d_array_and_one_of_arrays_per_presentation_read_alike(tmp_path):
    data = np.random.default_rng(2).standard_normal((50, 4)).astype(np.float32)
    one = tmp_path / "lh.one.func.gii"
    nib.save(nib.gifti.GiftiImage(darrays=[nib.gifti.GiftiDataArray(data, datatype="NIFTI_TYPE_FLOAT32")]), one)
    many = write_gifti_betas(tmp_path / "rh.many.func.gii", data)
    for path, hemi in ((one, "left"), (many, "right")):
        source = encoding.io.surface.beta_source(path)
        assert (source.hemi, source.n_vertices, source.n_presentations) == (hemi, 50, 4)
        np.testing.assert_array_equal(encoding.io.surface.read_betas(source), data)


# ---------------------------------------------------------------- a native mesh (tests/native_handover.py)


@pytest.fixture
def native(tmp_path):
    return native_handover(tmp_path)


def test_native_mesh_import_round_trip_is_exact_and_the_study_holds_its_mesh(native):
    h = native
    root = h["root"]
    assert main(native_argv(h, root / "S")) == 0
    study = load_study(root / "S")
    meta = json.loads((root / "S" / "study.json").read_text())
    assert meta["mesh"] == "native" and meta["n_vertices"] == {"left": 642, "right": 162}
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    for side in ("left", "right"):
        for name, vertices in h["rois"].items():
            np.testing.assert_array_equal(vertex[(hemi == side) & (study.roi == name)], vertices[side])
    for split, resp in (("train", study.responses_train), ("test", study.responses_test)):
        order = h["order"][split]
        for n in range(resp.shape[1]):
            for r, t in enumerate(np.flatnonzero(order == n)):
                want = np.array([h["betas"][split][s][v, t] for s, v in zip(hemi, vertex)])
                np.testing.assert_array_equal(resp[r, n], want)
    # the mesh is in the study, as GIFTI, exactly: the originals can go
    for side, prefix in (("left", "lh"), ("right", "rh")):
        s = h["surfaces"][side]
        for kind in ("pial", "inflated"):
            image = nib.load(root / "S" / "mesh" / f"{prefix}.{kind}.surf.gii")
            np.testing.assert_array_equal(image.darrays[0].data, s[kind])
            np.testing.assert_array_equal(image.darrays[1].data, s["faces"])
        flat = nib.load(root / "S" / "mesh" / f"{prefix}.flat.surf.gii")
        np.testing.assert_array_equal(flat.darrays[0].data[s["patch"]], s["flat"][s["patch"]])
        np.testing.assert_array_equal(np.sort(flat.darrays[1].data, axis=0), np.sort(patch_faces(s), axis=0))
    for f in [*h["mesh_files"]["left"].values(), *h["mesh_files"]["right"].values()]:
        f.unlink()
    mesh = load_native_mesh(study)
    assert mesh.has_flat and mesh.n_vertices == {"left": 642, "right": 162}
    # x, y: each vertex's flat position, one shift per hemisphere, the hemispheres apart
    x, y = np.asarray(study.voxels["x"], float), np.asarray(study.voxels["y"], float)
    for side in ("left", "right"):
        at = h["surfaces"][side]["flat"][vertex[hemi == side]]
        np.testing.assert_allclose(y[hemi == side], at[:, 1], atol=1e-5)
        assert np.ptp(x[hemi == side] - at[:, 0]) < 1e-4
        np.testing.assert_array_equal(mesh.hemispheres[side].inflated, h["surfaces"][side]["inflated"])
    np.testing.assert_array_equal(mesh.hemispheres["left"].sulc, h["surfaces"]["left"]["sulc"])  # given
    assert sorted(meta["mesh_files"]["right"]) == ["flat", "inflated", "pial"]  # none given: the proxy
    assert x[hemi == "left"].max() < -HEMI_GAP / 2 + 1e-6 < HEMI_GAP / 2 - 1e-6 < x[hemi == "right"].min()


def _native_bad(h, bad) -> dict:
    """The options of the bad native hand-over ``bad`` (files written here)."""
    root, left, right = h["root"], h["mesh_files"]["left"], h["mesh_files"]["right"]
    surfaces = h["surfaces"]
    mesh = [*left.values(), *right.values()]

    def swap(old, new):
        return {"--mesh-files": [str(new if p == old else p) for p in mesh]}

    if bad == "vertex counts differ":  # the right hemisphere's inflated sphere given as the left's
        nib.freesurfer.write_geometry(root / "x" / "lh.inflated", surfaces["right"]["inflated"],
                                      surfaces["right"]["faces"])
        return swap(left["inflated"], root / "x" / "lh.inflated")
    if bad == "face index out of range":
        faces = surfaces["left"]["faces"].copy()
        faces[7, 1] = 642
        nib.freesurfer.write_geometry(root / "x" / "lh.inflated", surfaces["left"]["inflated"], faces)
        return swap(left["inflated"], root / "x" / "lh.inflated")
    if bad == "another triangulation":
        nib.freesurfer.write_geometry(root / "x" / "lh.inflated", surfaces["left"]["inflated"],
                                      surfaces["left"]["faces"][:, [0, 2, 1]])
        return swap(left["inflated"], root / "x" / "lh.inflated")
    if bad == "patch index out of range":
        s = surfaces["left"]
        write_patch(root / "x" / "lh.full.flat.patch.3d", np.append(s["patch"], 642), np.zeros((len(s["patch"]) + 1, 3)),
                    np.zeros(len(s["patch"]) + 1, bool))
        return swap(left["flat"], root / "x" / "lh.full.flat.patch.3d")
    if bad == "flat surface not flat":
        s = surfaces["right"]
        write_gifti_surface(root / "x" / "sub-01_hemi-R_flat.surf.gii", s["pial"], patch_faces(s))
        return swap(right["flat"], root / "x" / "sub-01_hemi-R_flat.surf.gii")
    if bad == "betas vs mesh":
        np.save(root / "x" / "lh.test.npy", np.zeros((162, 6), np.float32))
        return {"--betas-test": [str(root / "x" / "lh.test.npy"), str(h["files"]["test"][1])]}
    if bad == "label out of range":
        write_label(root / "lh.V1.label", [3, 642])
        return {"--roi": [f"V1={root / 'lh.V1.label'}"]}
    if bad == "missing hemisphere":
        return {"--mesh-files": [str(p) for p in left.values()]}
    if bad == "no inflated surface":
        return {"--mesh-files": [str(p) for p in mesh if p != right["inflated"]]}
    if bad == "one flat surface":
        return {"--mesh-files": [str(p) for p in mesh if p != left["flat"]]}
    if bad == "kind not in the name":
        (root / "x" / "lh.surface.gii").write_bytes(left["pial"].read_bytes())
        return swap(left["pial"], root / "x" / "lh.surface.gii")
    if bad == "no mesh files":
        return {"--mesh-files": []}
    assert bad == "mesh files with a template"
    return {"--surface": ["fsaverage5"]}


@pytest.mark.parametrize("bad, expect", [
    ("vertex counts differ", "lh.inflated: has 162 vertices, lh.pial has 642"),
    ("face index out of range", "lh.inflated: face indices 0..642 fall outside its 642 vertices (0..641)"),
    ("another triangulation", "its faces are not those of lh.pial"),
    ("patch index out of range", "patch vertex indices 0..642 fall outside the mesh's 0..641"),
    ("flat surface not flat", "is not flat: its patch spans"),
    ("betas vs mesh", "has 162 vertices, the left hemisphere of the native mesh has 642"),
    ("label out of range", "fall outside the left hemisphere's 0..641"),
    ("missing hemisphere", "no right-hemisphere mesh files among lh.pial, lh.inflated"),
    ("no inflated surface", "the right hemisphere needs a midthickness or pial surface and an inflated one"),
    ("one flat surface", "a flat surface for the right hemisphere but none for the left"),
    ("kind not in the name", "cannot tell which surface this is from its name"),
    ("no mesh files", "--surface native needs --mesh-files"),
    ("mesh files with a template", "--mesh-files goes with --surface native"),
])
def test_bad_native_mesh_hand_over_is_refused_before_any_beta_is_read(native, monkeypatch, capsys, bad, expect):
    h = native
    (h["root"] / "x").mkdir()
    change = _native_bad(h, bad)
    assert_refused_before_betas(native_argv(h, h["root"] / "S", **change), h["root"], expect, monkeypatch, capsys)


def test_mesh_files_without_a_surface_are_refused(native, capsys):
    argv = native_argv(native, native["root"] / "S")
    at = argv.index("--surface")
    assert main(argv[:at] + argv[at + 2:]) == 2
    assert "--mesh-files goes with --surface native" in capsys.readouterr().err


def test_a_native_mesh_without_a_flat_surface_places_vertices_on_the_inflated_side_view(native):
    h = native
    mesh = [p for side in ("left", "right") for k, p in h["mesh_files"][side].items() if k != "flat"]
    assert main(native_argv(h, h["root"] / "S", **{"--mesh-files": [str(p) for p in mesh]})) == 0
    study = load_study(h["root"] / "S")
    assert not load_native_mesh(study).has_flat
    assert sorted(study.metadata["mesh_files"]["left"]) == ["inflated", "pial", "sulc"]
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    y = np.asarray(study.voxels["y"], float)
    for side in ("left", "right"):  # seen from the side: y is the inflated surface's z
        np.testing.assert_allclose(y[hemi == side], h["surfaces"][side]["inflated"][vertex[hemi == side], 2], atol=1e-5)


@pytest.mark.parametrize("name, hemi, kind", [
    ("lh.pial", "left", "pial"), ("rh.graymid", "right", "midthickness"), ("lh.sulc", "left", "sulc"),
    ("100307.L.midthickness.32k_fs_LR.surf.gii", "left", "midthickness"),
    ("100307.R.very_inflated.32k_fs_LR.surf.gii", "right", "inflated"),
    ("sub-01_hemi-R_white.surf.gii", "right", "white"), ("lh.full.flat.patch.3d", "left", "flat"),
])
def test_a_mesh_files_hemisphere_and_kind_come_from_its_name(tmp_path, name, hemi, kind):
    from encoding.io.native_mesh import mesh_file

    (tmp_path / name).write_bytes(b"")
    file = mesh_file(tmp_path / name)
    assert (file.hemi, file.kind, file.patch) == (hemi, kind, name.endswith("patch.3d"))
    (tmp_path / "lh.pial_to_white").write_bytes(b"")
    with pytest.raises(InputError, match="names pial and white"):
        mesh_file(tmp_path / "lh.pial_to_white")
