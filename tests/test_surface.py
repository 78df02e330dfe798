"""Surface studies: the format, GIFTI maps, the ROIs on fsaverage5, the fit's maps and the flat cortex figures."""
from __future__ import annotations

import dataclasses
import json

import matplotlib
import nibabel as nib
import numpy as np
import pytest

matplotlib.use("Agg")
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402

from encoding.base.errors import InputError  # noqa: E402
from encoding.io.gifti import map_paths, read_gifti, read_surface_map, write_surface_map  # noqa: E402
from encoding.study import Categories, load_study, save_study  # noqa: E402

nilearn = pytest.importorskip("nilearn")

from encoding.viz import cortex_views as cortex  # noqa: E402
from encoding.viz.colours import NOT_FITTED_GREY, layer_palette
from encoding.viz.flatmap_data import flatmap_data  # noqa: E402
from encoding.fit import load_fit  # noqa: E402
from encoding.surface import HEMI_GAP, flat_offsets, load_mesh  # noqa: E402
from matplotlib.path import Path  # noqa: E402
from synthetic_fmri.generator import PRESETS, simulate_study  # noqa: E402
from synthetic_fmri.surface_layout import CENTROIDS, calcarine_fundus, edge_graph, fsaverage_layout, geodesic  # noqa: E402
from synthetic_fmri.layout import ROIS  # noqa: E402
from fake_fit import write_fake_fit  # noqa: E402

PER_ROI = 80
SPACES = ["conv1", "conv2", "conv3", "conv4", "conv5"]
# the seed's gradient: each ROI's best layer (what the fake fit below says)
BEST = {"V1": "conv1", "V2": "conv1", "V3": "conv2", "V4": "conv3", "LO": "conv3", "OFA": "conv4", "FFA": "conv5",
        "EBA": "conv4", "PPA": "conv5"}


@pytest.fixture(scope="module")
def mesh():
    return load_mesh("fsaverage5")


@pytest.fixture(scope="module")
def layout():
    return fsaverage_layout(PER_ROI)


@pytest.fixture(scope="module")
def surface_study(tmp_path_factory, layout):
    """A synthetic surface study (random feature spaces, so it is quick) and a fake fit of known best layers."""
    root = tmp_path_factory.mktemp("surface")
    rng = np.random.default_rng(0)
    design = dataclasses.replace(PRESETS["tiny"], n_train=30, n_test=10, image_size=8)
    n = design.n_train + design.n_test
    spaces = {s: rng.standard_normal((n, 6)) for s in SPACES}
    images = rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8)
    labels = (rng.random((n, 3)) < 0.5).astype(np.uint8)
    cats = Categories(["face", "body", "building"], labels[:30], labels[30:])
    study = simulate_study(spaces, images[:30], images[30:], design, seed=0, categories=cats, layout=layout)
    save_study(study, root / "S")
    v = study.n_voxels
    roi = np.asarray(study.roi)
    stationary = rng.random(v) < 0.8
    test_r = rng.uniform(0.35, 0.6, v)  # above the cutoff (n_test 126 at p 1e-3: r 0.29): opaque
    best = np.array([BEST[r] for r in roi], dtype=object)
    fit = write_fake_fit(root / "FIT", root / "S", roi, stationary, test_r, best, np.ones(v, bool), SPACES, rng)
    return dict(root=root, study=load_study(root / "S"), fit=fit, stationary=stationary, best=best, test_r=test_r)


# ---------------------------------------------------------------- the ROIs on fsaverage5


def test_each_roi_has_its_size_half_per_hemisphere_no_vertex_twice(layout, mesh):
    for name in ROIS:
        for hemi in ("left", "right"):
            assert ((layout.roi == name) & (layout.hemi == hemi)).sum() == PER_ROI // 2, (name, hemi)
    for hemi in ("left", "right"):
        on = layout.vertex[layout.hemi == hemi]
        assert len(np.unique(on)) == len(on)
        assert mesh[hemi].on_patch[on].all()  # every vertex is drawn on the flat patch


def test_grown_rois_sit_at_their_published_centroids(mesh):
    big = fsaverage_layout(150)
    for hemi, mirror in (("left", 1.0), ("right", -1.0)):
        xyz = mesh[hemi].midthickness
        for name, centre in CENTROIDS.items():
            at = xyz[big.vertex[(big.roi == name) & (big.hemi == hemi)]].mean(axis=0)
            want = np.array(centre) * np.array([mirror, 1, 1])
            assert np.linalg.norm(at - want) < 10.0, (hemi, name, at.round(1), want)
            assert np.sign(at[0]) == (-1 if hemi == "left" else 1)


def test_v1_v2_v3_are_nested_bands_around_the_calcarine(mesh):
    big = fsaverage_layout(150)
    for hemi in ("left", "right"):
        m = mesh[hemi]
        distance = geodesic(edge_graph(m), calcarine_fundus(m, hemi))
        d = {r: distance[big.vertex[(big.roi == r) & (big.hemi == hemi)]] for r in ("V1", "V2", "V3")}
        assert d["V1"].max() <= d["V2"].min() and d["V2"].max() <= d["V3"].min()  # bands, in order
        # V2 and V3 lie on both banks: above and below the calcarine (z of the fundus)
        fundus_z = np.median(m.midthickness[calcarine_fundus(m, hemi), 2])
        for r in ("V2", "V3"):
            z = m.midthickness[big.vertex[(big.roi == r) & (big.hemi == hemi)], 2]
            assert (z > fundus_z).sum() > 10 and (z < fundus_z).sum() > 10, (hemi, r)
        # the calcarine's fundus is deep (sulcal depth) and medial
        fundus = calcarine_fundus(m, hemi)
        assert (m.sulc[fundus] > 0).mean() > 0.8 and np.abs(m.midthickness[fundus, 0]).max() < 22


def test_the_surface_study_is_the_sheet_study_at_other_places(layout):
    """The same generator: at one seed the responses and truth are the sheet's, only where voxels sit differs."""
    rng = np.random.default_rng(3)
    design = dataclasses.replace(PRESETS["tiny"], n_train=20, n_test=6, image_size=8, voxels_per_roi=PER_ROI)
    spaces = {s: rng.standard_normal((26, 5)) for s in SPACES}
    images = rng.integers(0, 255, (26, 8, 8, 3), dtype=np.uint8)
    sheet = simulate_study(spaces, images[:20], images[20:], design, seed=5)
    surface = simulate_study(spaces, images[:20], images[20:], design, seed=5, layout=layout)
    np.testing.assert_array_equal(sheet.roi, surface.roi)  # both list the ROIs in order, PER_ROI vertices each
    np.testing.assert_array_equal(sheet.responses_test, surface.responses_test)
    np.testing.assert_array_equal(sheet.truth["space"], surface.truth["space"])
    assert sheet.mask is not None and surface.mask is None and surface.metadata["mesh"] == "fsaverage5"


# ---------------------------------------------------------------- the format


def test_surface_study_round_trips_with_hemi_and_vertex(surface_study, layout):
    study = surface_study["study"]
    assert study.mesh == "fsaverage5" and study.mask is None
    assert not {"i", "j", "k"} & set(study.voxels)
    np.testing.assert_array_equal(np.asarray(study.voxels["vertex"]).astype(int), layout.vertex)
    np.testing.assert_array_equal(np.asarray(study.voxels["hemi"]).astype(str), layout.hemi.astype(str))
    np.testing.assert_array_equal(np.asarray(study.truth["vertex"]).astype(int), layout.vertex)
    assert json.loads((study.path / "study.json").read_text())["mesh"] == "fsaverage5"


def test_flat_positions_are_the_flat_mesh_side_by_side(surface_study, mesh):
    study = surface_study["study"]
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    x, y = np.asarray(study.voxels["x"], float), np.asarray(study.voxels["y"], float)
    for h in ("left", "right"):
        from nilearn import datasets

        flat = np.asarray(datasets.load_fsaverage("fsaverage5")["flat"].parts[h].coordinates)[vertex[hemi == h]]
        np.testing.assert_allclose(y[hemi == h], flat[:, 1], atol=1e-4)
        dx = x[hemi == h] - flat[:, 0]
        assert np.ptp(dx) < 1e-4  # one rigid shift per hemisphere
    assert x[hemi == "left"].max() < -HEMI_GAP / 2 + 1e-6 < HEMI_GAP / 2 - 1e-6 < x[hemi == "right"].min()


@pytest.mark.parametrize("change, expect", [
    (lambda v: v["vertex"].__setitem__(0, 10242), "vertices must be 0..10241"),
    (lambda v: v["vertex"].__setitem__(1, v["vertex"][0]), "listed twice"),
    (lambda v: v["hemi"].__setitem__(0, "both"), "column hemi must be left or right"),
    (lambda v: v.pop("hemi"), "lacks column hemi"),
])
def test_bad_surface_voxels_are_refused(surface_study, tmp_path, change, expect):
    study = surface_study["study"]
    voxels = {k: np.array(v, dtype=object if k == "hemi" else None) for k, v in study.voxels.items()}
    change(voxels)
    bad = dataclasses.replace(study, voxels=voxels, path=tmp_path)
    with pytest.raises(InputError, match=expect):
        bad.validate()


def test_unknown_mesh_and_a_mask_are_refused(surface_study):
    study = surface_study["study"]
    with pytest.raises(InputError, match="mesh 'fsaverage7' is not one of"):
        dataclasses.replace(study, metadata={**study.metadata, "mesh": "fsaverage7"}).validate()
    mask = nib.Nifti1Image(np.ones((2, 2, 2), np.uint8), np.eye(4))
    with pytest.raises(InputError, match="has no mask.nii.gz"):
        dataclasses.replace(study, mask=mask).validate()


def test_gifti_maps_round_trip_exactly(surface_study, tmp_path):
    study = surface_study["study"]
    rng = np.random.default_rng(1)
    values = rng.standard_normal(study.n_voxels).astype(np.float32)
    paths = write_surface_map(values, study, tmp_path, "m", fill=np.nan)
    assert [p.name for p in paths] == ["m.L.func.gii", "m.R.func.gii"]
    np.testing.assert_array_equal(read_surface_map(tmp_path, "m", study), values)
    # read independently: nibabel, the right structure, the value at the vertex, the fill elsewhere
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    for h, path in map_paths(tmp_path, "m").items():
        image = nib.load(path)
        data = image.darrays[0].data
        assert data.shape == (10242,) and data.dtype == np.float32
        assert image.meta["AnatomicalStructurePrimary"] == ("CortexLeft" if h == "left" else "CortexRight")
        np.testing.assert_array_equal(data[vertex[hemi == h]], values[hemi == h])
        off = np.setdiff1d(np.arange(10242), vertex[hemi == h])
        assert np.isnan(data[off]).all()
    codes = rng.integers(0, 8, study.n_voxels)
    write_surface_map(codes, study, tmp_path, "c", fill=0, dtype=np.int16)
    assert read_gifti(tmp_path / "c.L.func.gii").dtype == np.int32
    np.testing.assert_array_equal(read_surface_map(tmp_path, "c", study), codes)


def test_fit_writes_gifti_maps_of_its_columns(surface_study, tmp_path):
    from p2v.cli import main

    study = surface_study["study"]
    store = tmp_path / "F"
    assert main(["extract", "--study", str(study.path), "--model", "categories", "--out", str(store)]) == 0
    assert main(["fit", "--study", str(study.path), "--features", str(store), "--out", str(tmp_path / "FIT")]) == 0
    fit = load_fit(tmp_path / "FIT")
    r = read_surface_map(tmp_path / "FIT", "test_r", study)
    np.testing.assert_array_equal(np.isnan(r), ~np.isfinite(fit.test_r))
    np.testing.assert_allclose(r[np.isfinite(r)], fit.test_r[np.isfinite(fit.test_r)], rtol=1e-6)
    assert not list((tmp_path / "FIT").glob("*.nii.gz"))


# ---------------------------------------------------------------- the flat cortex


def _render(fig) -> np.ndarray:
    fig.set_dpi(300)  # a vertex's cell is ~3 mm across: at 300 dpi ~15 pixels, its outline 2
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3] / 255.0


def _near(image, rgb, tol=0.02):
    return np.all(np.abs(image - np.asarray(rgb)[:3]) < tol, axis=-1)


def test_flat_cortex_puts_each_layer_colour_at_its_vertices(surface_study, mesh):
    study = surface_study["study"]
    data = flatmap_data(load_fit(surface_study["fit"]), study.voxels["x"], study.voxels["y"], rois=study.rois)
    c = cortex.study_cortex(data, study.voxels["hemi"], study.voxels["vertex"], study.mesh)
    fig = cortex.plot_cortex_layer(c, mesh)
    image = _render(fig)
    height = image.shape[0]
    (ax,) = [a for a in fig.axes if a.get_label() == "cortex flat"]
    to_pixel = ax.transData
    xy = np.column_stack([data.x, data.y])
    px = to_pixel.transform(xy)
    cols, rows = px[:, 0].astype(int), (height - px[:, 1]).astype(int)
    palette = layer_palette(SPACES)
    fitted = surface_study["stationary"]
    labels = [t.get_window_extent() for t in ax.texts]  # the ROI names (and their halo, 1.5 pt) hide what is under
    free = np.array([not any(b.x0 - 8 <= p[0] <= b.x1 + 8 and b.y0 - 8 <= p[1] <= b.y1 + 8 for b in labels) for p in px])
    # a vertex on the patch's cut can have a sliver of a cell, under its outline: test those of >= 4 mm^2
    # (a typical cell is ~7 mm^2)
    hemi, vertex = np.asarray(study.voxels["hemi"]).astype(str), np.asarray(study.voxels["vertex"]).astype(int)
    area = np.zeros(len(vertex))
    for h in ("left", "right"):
        rows_h = np.flatnonzero(hemi == h)
        quads, owner = cortex.dual_cells(mesh[h], 0.0, vertex[rows_h])
        x_, y_ = quads[..., 0], quads[..., 1]
        quad_area = 0.5 * np.abs((x_ * np.roll(y_, -1, axis=1) - np.roll(x_, -1, axis=1) * y_).sum(axis=1))
        per_vertex = np.bincount(owner, weights=quad_area, minlength=10242)
        area[rows_h] = per_vertex[vertex[rows_h]]
    assert 5 < np.median(area) < 10
    free &= area >= 4.0
    assert free.sum() > 300  # enough vertices left to test

    def around(v):
        return image[rows[v] - 3:rows[v] + 4, cols[v] - 3:cols[v] + 4]

    # at each fitted vertex's flat position, its best layer's colour (they are all significant: opaque)
    hits = [_near(around(v), palette[SPACES.index(surface_study["best"][v])], tol=0.03).any()
            for v in np.flatnonzero(fitted & free)]
    assert np.all(hits), np.mean(hits)
    grey = [_near(around(v), NOT_FITTED_GREY, tol=0.02).any() for v in np.flatnonzero(~fitted & free)]
    assert np.all(grey), np.mean(grey)
    # and every pixel of a layer's colour inside the map lies within a cell of a vertex of that layer
    inverse = to_pixel.inverted()
    box = ax.get_window_extent()
    for space in sorted(set(surface_study["best"][fitted])):
        r, cc = np.nonzero(_near(image, palette[SPACES.index(space)], tol=0.03))
        inside = (cc >= box.x0) & (cc <= box.x1) & (height - r >= box.y0) & (height - r <= box.y1)
        assert inside.sum() >= 5, space
        at = inverse.transform(np.column_stack([cc[inside] + 0.5, height - r[inside] - 0.5]))
        in_cell = np.zeros(len(at), bool)
        pixel_mm = abs(inverse.transform([[1.0, 0.0]])[0, 0] - inverse.transform([[0.0, 0.0]])[0, 0])
        for h in ("left", "right"):
            own = fitted & (surface_study["best"] == space) & (hemi == h)
            if own.any():
                quads, _ = cortex.dual_cells(mesh[h], flat_offsets(mesh)[h], vertex[own])
                for quad in quads:
                    in_cell |= Path(quad).contains_points(at, radius=2 * pixel_mm)
        assert in_cell.all(), (space, (~in_cell).sum())


def test_figures_job_on_a_surface_study(surface_study, tmp_path):
    from encoding.viz.fit_figures import write_figures

    paths = write_figures(surface_study["fit"], tmp_path / "FIG")
    summary = json.loads((paths.out / "figures.json").read_text())
    files = summary["cortex"]["files"]
    assert {"flat_accuracy.png", "flat_accuracy.svg", "flat_best_layer.png", "flat_best_layer.svg",
            "inflated_test_r.png", "inflated_best_space.png"} <= set(files)
    for name in files:
        if name.endswith(".png"):
            image = matplotlib.image.imread(paths.out / name)[..., :3]
            assert image.shape[1] > 600 and image.var() > 1e-3, name
    assert sorted(summary["gifti"]) == ["accuracy_map.L.func.gii", "accuracy_map.R.func.gii", "layer_map.L.func.gii",
                                        "layer_map.R.func.gii"]
    code = read_surface_map(paths.out, "layer_map", surface_study["study"])
    want = np.where(surface_study["stationary"], [SPACES.index(b) + 1 for b in surface_study["best"]], 0)
    np.testing.assert_array_equal(code, want)


def test_without_nilearn_the_cortex_skip_is_one_line(surface_study, tmp_path, no_nilearn, capsys):
    from encoding.viz.fit_figures import write_figures

    paths = write_figures(surface_study["fit"], tmp_path / "FIG")
    lines = [line for line in capsys.readouterr().out.splitlines() if "skipped" in line]
    assert len(lines) == 1 and "cortex flatmaps skipped: nilearn is not installed" in lines[0]
    assert paths.layer_png.exists() and not list(paths.out.glob("flat_*"))



def test_a_native_mesh_study_validates_and_its_cortex_figures_are_skipped_in_one_line(surface_study, capsys):
    study = surface_study["study"]
    native = dataclasses.replace(study, metadata={**study.metadata, "mesh": "native",
                                                  "n_vertices": {"left": 10242, "right": 10242}})
    native.validate()
    small = dataclasses.replace(study, metadata={**study.metadata, "mesh": "native",
                                                 "n_vertices": {"left": 100, "right": 100}})
    with pytest.raises(InputError, match="vertices must be 0..99"):
        small.validate()
    with pytest.raises(InputError, match='needs "n_vertices"'):
        dataclasses.replace(study, metadata={**study.metadata, "mesh": "native"}).validate()
    data = flatmap_data(load_fit(surface_study["fit"]), study.voxels["x"], study.voxels["y"], rois=study.rois)
    said = cortex.write_flat_cortex(data, native, "unused")
    assert "this study is on native" in said["skipped"]
    assert capsys.readouterr().out.count("cortex flatmaps skipped") == 1


def test_simulate_on_fsaverage5_without_nilearn_is_one_line_before_any_work(tmp_path, no_nilearn, capsys):
    from p2v.cli import main

    load_mesh.cache_clear()  # a mesh loaded earlier in this process would not need nilearn
    try:
        out = tmp_path / "S"
        assert main(["simulate", "--preset", "tiny", "--space", "fsaverage5", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "needs nilearn, which is not installed" in err
        assert not out.exists()
    finally:
        load_mesh.cache_clear()


# ---------------------------------------------------------------- a study on its own mesh (tests/native_handover.py)


NATIVE_BEST = {"V1": "conv1", "FFA": "conv5"}


def _native_study(root, flat: bool = True):
    """A native-mesh study imported from tests/native_handover.py (with or without its flat surfaces), a fake fit."""
    from native_handover import native_argv, native_handover
    from p2v.cli import main

    h = native_handover(root)
    mesh = [p for side in ("left", "right") for k, p in h["mesh_files"][side].items() if flat or k != "flat"]
    assert main(native_argv(h, root / "S", **{"--mesh-files": [str(p) for p in mesh]})) == 0
    study = load_study(root / "S")
    rng = np.random.default_rng(4)
    v, roi = study.n_voxels, np.asarray(study.roi)
    stationary = rng.random(v) < 0.8
    best = np.array([NATIVE_BEST[r] for r in roi], dtype=object)
    fit = write_fake_fit(root / "FIT", root / "S", roi, stationary, rng.uniform(0.35, 0.6, v), best, np.ones(v, bool),
                         SPACES, rng)
    return dict(study=study, fit=fit, stationary=stationary, best=best)


@pytest.fixture(scope="module")
def native_study(tmp_path_factory):
    return _native_study(tmp_path_factory.mktemp("native"))


def test_figures_on_a_native_mesh_put_each_layer_colour_at_its_flat_position(native_study, tmp_path):
    from encoding.io.native_mesh import load_native_mesh
    from encoding.viz.fit_figures import write_figures

    paths = write_figures(native_study["fit"], tmp_path / "FIG")
    record = json.loads((paths.out / "figures.json").read_text())["cortex"]
    assert record["mesh"] == "native" and set(record["files"]) == {
        "flat_accuracy.png", "flat_accuracy.svg", "flat_best_layer.png", "flat_best_layer.svg", "inflated_test_r.png",
        "inflated_best_space.png"}
    for name in record["files"]:
        if name.endswith(".png"):
            assert matplotlib.image.imread(paths.out / name)[..., :3].var() > 1e-3, name
    image = matplotlib.image.imread(paths.out / "flat_best_layer.png")[..., :3]
    # the same figure drawn here, on the study's own mesh, says where each flat position lies in the PNG
    study = native_study["study"]
    data = flatmap_data(load_fit(native_study["fit"]), study.voxels["x"], study.voxels["y"], rois=study.rois)
    c = cortex.study_cortex(data, study.voxels["hemi"], study.voxels["vertex"], "native")
    fig = cortex.plot_cortex_layer(c, load_native_mesh(study).hemispheres,
                                   title="FIT: best space per vertex on the native mesh (left | right hemisphere)")
    fig.set_dpi(150)
    FigureCanvasAgg(fig).draw()
    (ax,) = [a for a in fig.axes if a.get_label() == "cortex flat"]
    px = ax.transData.transform(np.column_stack([data.x, data.y]))
    cols, rows = px[:, 0].astype(int), (image.shape[0] - px[:, 1]).astype(int)
    labels = [t.get_window_extent() for t in ax.texts]
    free = np.array([not any(b.x0 - 6 <= p[0] <= b.x1 + 6 and b.y0 - 6 <= p[1] <= b.y1 + 6 for b in labels) for p in px])
    fitted = native_study["stationary"]
    assert (free & fitted).sum() > 30 and (free & ~fitted).sum() > 5
    palette = layer_palette(SPACES)

    def around(v):
        return image[rows[v] - 2:rows[v] + 3, cols[v] - 2:cols[v] + 3]

    for v in np.flatnonzero(free):
        want = palette[SPACES.index(native_study["best"][v])] if fitted[v] else NOT_FITTED_GREY
        assert _near(around(v), want, tol=0.03).any(), (v, study.voxels["hemi"][v], study.voxels["vertex"][v])
    # and the other layer's colour is not there: the vertices' cells, not their neighbours'
    for v in np.flatnonzero(free & fitted):
        other = "conv5" if native_study["best"][v] == "conv1" else "conv1"
        assert not _near(image[rows[v], cols[v]][None, None], palette[SPACES.index(other)], tol=0.03).any(), v


def test_a_native_mesh_without_a_flat_surface_gets_its_inflated_views_and_one_line(tmp_path, capsys):
    from encoding.viz.fit_figures import write_figures

    native = _native_study(tmp_path, flat=False)
    capsys.readouterr()
    paths = write_figures(native["fit"], tmp_path / "FIG")
    lines = [line for line in capsys.readouterr().out.splitlines() if "skipped" in line]
    assert len(lines) == 1 and "cortex flatmap skipped: the study's native mesh has no flat surface" in lines[0]
    record = json.loads((paths.out / "figures.json").read_text())["cortex"]
    assert record["files"] == ["inflated_test_r.png", "inflated_best_space.png"] and "flat_skipped" in record
    assert not list(paths.out.glob("flat_*"))
    for name in record["files"]:
        assert matplotlib.image.imread(paths.out / name)[..., :3].var() > 1e-3, name


def test_a_native_mesh_without_nilearn_draws_the_flatmap_and_skips_the_inflated_views(native_study, tmp_path,
                                                                                      no_nilearn, capsys):
    from encoding.viz.fit_figures import write_figures

    paths = write_figures(native_study["fit"], tmp_path / "FIG")
    lines = [line for line in capsys.readouterr().out.splitlines() if "skipped" in line]
    assert lines == ['inflated views skipped: nilearn is not installed (pip install "pixels2voxels[brain]")']
    assert (paths.out / "flat_best_layer.png").exists() and not list(paths.out.glob("inflated_*"))


def test_the_sulcal_proxy_has_the_sign_of_freesurfers_sulcal_depth(mesh):
    from encoding.io.native_mesh import sulcal_proxy

    for h in ("left", "right"):
        proxy = sulcal_proxy(mesh[h].midthickness, mesh[h].faces)
        assert np.mean(np.sign(proxy) == np.sign(mesh[h].sulc)) > 0.8, h
