"""Maps on a brain: which studies get them, the volumes given to nilearn, the colours where the voxels are."""
from __future__ import annotations

import json
import time

import matplotlib
import nibabel as nib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402

from encoding.viz import volume_views as brain  # noqa: E402
from encoding.viz.flatmap_data import flatmap_data
from encoding.viz.colours import layer_palette  # noqa: E402
from encoding.io.volume import lightbox_xy  # noqa: E402
from encoding.fit import load_fit  # noqa: E402
from encoding.study import Study, load_study, save_study  # noqa: E402
from encoding.viz.fit_figures import write_figures  # noqa: E402
from fake_fit import write_fake_fit  # noqa: E402

nilearn = pytest.importorskip("nilearn")

FSL_2MM = np.array([[-2.0, 0, 0, 90], [0, 2.0, 0, -126], [0, 0, 2.0, -72], [0, 0, 0, 1]])
SPACES = ["conv1", "conv2", "conv3", "gabor"]
# ROI -> (best space, blob centres in MNI mm: left and right occipital cortex, on the fsaverage pial surface)
ROIS = {
    "V1": ("conv1", [(-9, -91, 4), (11, -91, 5)]),
    "V2": ("conv2", [(-10, -95, 16), (16, -96, 14)]),
    "V4": ("conv3", [(-30, -79, -14), (32, -77, -13)]),
}
PER_BLOB = 14


def blobs(mask: np.ndarray, affine: np.ndarray, centres, per_blob: int) -> list[np.ndarray]:
    """Per centre, the ``per_blob`` brain voxels nearest it (ijk), none taken twice."""
    ijk = np.argwhere(mask)
    xyz = ijk @ affine[:3, :3].T + affine[:3, 3]
    free = np.ones(len(ijk), bool)
    out = []
    for c in centres:
        d = np.where(free, np.linalg.norm(xyz - np.asarray(c, float), axis=1), np.inf)
        take = np.argsort(d)[:per_blob]
        free[take] = False
        out.append(ijk[take])
    return out


@pytest.fixture(scope="module")
def mni(tmp_path_factory):
    """A study on FSL's MNI152 2 mm grid (blobs in nilearn's brain mask) and a fit with known layers."""
    from nilearn import datasets, image

    root = tmp_path_factory.mktemp("brain")
    template_mask = datasets.load_mni152_brain_mask(resolution=2)
    on_grid = image.resample_img(template_mask, target_affine=FSL_2MM, target_shape=(91, 109, 91),
                                 interpolation="nearest", force_resample=True, copy_header=True)
    in_brain = np.asarray(on_grid.dataobj) > 0
    roi, ijk = [], []
    for name, (_, centres) in ROIS.items():
        for blob in blobs(in_brain, FSL_2MM, centres, PER_BLOB):
            roi += [name] * len(blob)
            ijk.append(blob)
    roi = np.array(roi, dtype=object)
    ijk = np.concatenate(ijk)
    v = len(roi)
    mask = np.zeros((91, 109, 91), np.uint8)
    mask[tuple(ijk.T)] = 1
    x, y = lightbox_xy(ijk)
    study = Study(
        name="mni", subject="", rois=list(ROIS),
        stimuli_train=np.zeros((4, 4, 4, 3), np.uint8), stimuli_test=np.zeros((3, 4, 4, 3), np.uint8),
        responses_train=np.zeros((2, 4, v), np.float32), responses_test=np.zeros((2, 3, v), np.float32),
        voxels={"voxel": np.arange(v), "roi": roi, "x": x, "y": y, "i": ijk[:, 0], "j": ijk[:, 1], "k": ijk[:, 2]},
        mask=nib.Nifti1Image(mask, FSL_2MM),
    )
    save_study(study, root / "S")
    rng = np.random.default_rng(0)
    stationary = rng.random(v) < 0.8
    test_r = rng.uniform(-0.05, 0.6, v)
    best = np.array([ROIS[r][0] for r in roi], dtype=object)
    n_test = 126
    fit = write_fake_fit(root / "FIT", root / "S", roi, stationary, test_r, best, test_r > 0.3, SPACES, rng, n_test)
    study = load_study(root / "S")
    data = flatmap_data(load_fit(fit), study.voxels["x"], study.voxels["y"], rois=study.rois)
    started = time.perf_counter()
    paths = write_figures(fit, root / "FIG")
    seconds = time.perf_counter() - started
    return dict(root=root, fit=fit, study=study, data=data, out=paths.out, ijk=ijk, roi=roi, best=best,
                stationary=stationary, test_r=test_r, seconds=seconds)


def read_png(path) -> np.ndarray:
    return mpimg.imread(path)[..., :3]


def near(image: np.ndarray, rgb, tol: float = 0.02) -> np.ndarray:
    return np.all(np.abs(image - np.asarray(rgb)[:3]) < tol, axis=-1)


# ---------------------------------------------------------------- which studies


def _with(study: Study, **changes) -> Study:
    import dataclasses

    return dataclasses.replace(study, **changes)


def test_space_from_grid_metadata_or_header(mni):
    study = mni["study"]
    assert brain.standard_space(study)[0] == "MNI152"
    assert "FSL MNI152 2 mm" in brain.standard_space(study)[1]
    data = np.asarray(study.mask.dataobj)
    # shifted by one voxel: no longer the template grid
    shifted = nib.Nifti1Image(data, FSL_2MM + np.array([[0, 0, 0, 2.0]] + [[0] * 4] * 3))
    assert brain.standard_space(_with(study, mask=shifted))[0] is None
    assert brain.standard_space(_with(study, mask=shifted, metadata={"space": "MNI152NLin2009cAsym"}))[0] == "MNI152"
    # study.json's word wins over the grid, both ways
    assert brain.standard_space(_with(study, metadata={"space": "T1w"}))[0] is None
    coded = nib.Nifti1Image(data, FSL_2MM + np.array([[0, 0, 0, 2.0]] + [[0] * 4] * 3))
    coded.header.set_sform(coded.affine, code=brain.NIFTI_XFORM_MNI_152)
    assert brain.standard_space(_with(study, mask=coded))[0] == "MNI152"
    assert brain.standard_space(_with(study, mask=None)) == (None, "study has no mask.nii.gz")


# ---------------------------------------------------------------- the volumes given to nilearn


def test_volumes_are_nonzero_exactly_at_fitted_voxels_with_layer_codes(mni):
    maps = brain.brain_maps(mni["data"], mni["study"])
    codes = np.asarray(maps.best_space.dataobj)
    r = np.asarray(maps.test_r.dataobj)
    assert codes.shape == (91, 109, 91) and np.allclose(maps.best_space.affine, FSL_2MM)
    fitted = mni["ijk"][mni["stationary"]]
    expected = np.zeros(codes.shape, bool)
    expected[tuple(fitted.T)] = True
    np.testing.assert_array_equal(codes > 0, expected)
    np.testing.assert_array_equal(r > 0, expected)  # r <= 0 is floored, not dropped
    want = np.array([SPACES.index(b) + 1 for b in mni["best"][mni["stationary"]]])
    np.testing.assert_array_equal(codes[tuple(fitted.T)], want)
    np.testing.assert_allclose(r[tuple(fitted.T)], np.maximum(mni["test_r"][mni["stationary"]], brain.R_FLOOR),
                               rtol=1e-6)


def test_layer_colormap_is_the_flatmaps():
    cmap = brain.layer_colormap(SPACES)
    np.testing.assert_allclose(cmap(np.arange(len(SPACES))), layer_palette(SPACES))
    # codes 1..K on the [0.5, K + 0.5] scale land on palette entry code - 1
    norm = matplotlib.colors.Normalize(0.5, len(SPACES) + 0.5)
    np.testing.assert_allclose(cmap(norm(np.arange(1, len(SPACES) + 1))), layer_palette(SPACES))


def test_surface_vertices_sit_at_their_voxels(mni):
    maps = brain.brain_maps(mni["data"], mni["study"])
    mesh, _ = brain.fsaverage5()
    surf = brain.surface_maps(maps, mesh)
    codes = np.asarray(maps.best_space.dataobj)
    vox = np.argwhere(codes > 0)
    vox_xyz = vox @ FSL_2MM[:3, :3].T + FSL_2MM[:3, 3]
    vox_code = codes[tuple(vox.T)]
    for hemi in ("left", "right"):
        best = surf[hemi]["best_space"]
        shown = np.flatnonzero(best > 0)
        assert shown.size >= 5, hemi
        assert np.isfinite(surf[hemi]["test_r"][shown]).all() and np.isnan(surf[hemi]["test_r"][best == 0]).all()
        mid = (np.asarray(mesh["pial"].parts[hemi].coordinates) + np.asarray(mesh["white_matter"].parts[hemi].coordinates)) / 2
        for vertex in shown:
            d = np.linalg.norm(vox_xyz - mid[vertex], axis=1)
            same = d[vox_code == best[vertex]]
            # a voxel of the vertex's layer lies within the line's reach (half the cortex + one voxel)
            assert same.min() < 6.0, (hemi, vertex, same.min())
        # every hemisphere shows each layer it holds voxels of
        side = vox_xyz[:, 0] < 0 if hemi == "left" else vox_xyz[:, 0] > 0
        assert set(np.unique(best[shown])) == set(np.unique(vox_code[side]))


# ---------------------------------------------------------------- the rendered figures


def test_brain_pngs_are_written_non_blank_and_recorded(mni):
    out = mni["out"]
    names = [f"brain_{view}_{which}.png" for which in brain.MAPS for view in ("glass", "slices", "surface")]
    summary = json.loads((out / "figures.json").read_text())
    assert summary["brain"]["space"] == "MNI152" and sorted(summary["brain"]["files"]) == sorted(names)
    for name in names:
        image = read_png(out / name)
        assert image.shape[0] > 200 and image.shape[1] > 400, name
        assert image.var() > 1e-3, name
    assert (out / "layer_map.png").exists() and (out / "accuracy_map.png").exists()
    print(f"write_figures with brain views: {mni['seconds']:.1f} s")


def test_glass_brain_places_layer_colours_over_their_voxels(mni):
    """In the axial projection, each pixel of layer k's colour lies over (x, y) of a voxel of layer k."""
    maps = brain.brain_maps(mni["data"], mni["study"])
    fig = brain.plot_glass(maps, "best_space")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3] / 255.0
    height = image.shape[0]
    (ax,) = [ax for ax in fig.axes if ax.get_label() == "glass z"]  # the axial projection: data coords are (x, y) mm
    codes = np.asarray(maps.best_space.dataobj)
    vox = np.argwhere(codes > 0)
    vox_xy = (vox @ FSL_2MM[:3, :3].T + FSL_2MM[:3, 3])[:, :2]
    vox_code = codes[tuple(vox.T)]
    bbox = ax.get_window_extent()
    inverse = ax.transData.inverted()
    palette = layer_palette(SPACES)
    for k in np.unique(vox_code):
        rows, cols = np.nonzero(near(image, palette[k - 1], tol=0.03))
        inside = (cols >= bbox.x0) & (cols <= bbox.x1) & (height - rows >= bbox.y0) & (height - rows <= bbox.y1)
        assert inside.sum() >= 10, f"{SPACES[k - 1]}: its colour is missing from the axial glass brain"
        xy = inverse.transform(np.column_stack([cols[inside] + 0.5, height - rows[inside] - 0.5]))
        d = np.min(np.linalg.norm(xy[:, None, :] - vox_xy[vox_code == k][None], axis=2), axis=1)
        assert np.percentile(d, 99) < 3.0, (SPACES[k - 1], np.percentile(d, 99))
    # and the unused layer's colour (gabor) is in no projection (only on the colour bar)
    unused = near(image, palette[SPACES.index("gabor")], tol=0.03)
    assert unused.sum() > 100  # the colour bar
    for panel in [a for a in fig.axes if a.get_label().startswith("glass ")]:
        box = panel.get_window_extent()
        assert not unused[int(height - box.y1):int(height - box.y0), int(box.x0):int(box.x1)].any()


def test_surface_shows_the_layer_colours(mni):
    image = read_png(mni["out"] / "brain_surface_best_space.png")
    palette = layer_palette(SPACES)
    colorbar_from = int(image.shape[1] * 0.9)  # the colour bar shows every colour: look left of it
    for space in ("conv1", "conv2", "conv3"):
        assert near(image[:, :colorbar_from], palette[SPACES.index(space)], tol=0.03).sum() >= 5, space


# ---------------------------------------------------------------- without nilearn


def test_without_nilearn_flatmaps_are_written_and_the_skip_is_said(mni, no_nilearn, capsys, tmp_path):
    paths = write_figures(mni["fit"], tmp_path / "FIG")
    said = capsys.readouterr().out
    lines = [line for line in said.splitlines() if "brain views skipped" in line]
    assert len(lines) == 1 and "nilearn is not installed" in lines[0] and brain.INSTALL_HINT in lines[0]
    assert paths.layer_png.exists() and paths.accuracy_png.exists() and paths.layer_nifti.exists()
    assert not list(paths.out.glob("brain_*"))
    assert "nilearn" in json.loads((paths.out / "figures.json").read_text())["brain"]["skipped"]


def test_page_shows_the_brain_views_and_an_offline_viewer(mni, tmp_path):
    """p2v page of an MNI152 study: the figures' brain PNGs embedded, nilearn's viewer in two frames with no
    reference to the network (its favicon link removed), and, where chromium is, nothing fails or is fetched."""
    import html
    import re

    from encoding.page.analysis_page import write_page

    result = write_page([mni["fit"]], tmp_path / "P", figures=[mni["out"]], verbose=False)
    page = result.path.read_text()
    for name in json.loads((mni["out"] / "figures.json").read_text())["brain"]["files"]:
        assert f'alt="{name}"' in page
    assert page.count('<iframe class="viewer"') == 2 and "no brain views" not in page
    inside = html.unescape(page)
    assert "brainsprite" in inside.lower()  # the viewer itself, inline
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:|//)""", inside, re.I)
    from headless import chromium_or_skip, visit  # tests/headless.py

    executable = chromium_or_skip()
    seen = visit(result.path, executable)
    assert seen.errors == [] and seen.requests == []
    assert all(i["decoded"] and i["naturalWidth"] > 0 for i in seen.images) and seen.hover["readout"]


# ---------------------------------------------------------------- an MNI152 volume study on the same flatmap


def test_mni_volume_study_is_projected_onto_the_vertices_nearest_its_voxels(mni):
    """Each drawn vertex's best space is that of a study voxel within reach of its white-to-pial line."""
    from encoding.viz import cortex_views as cortex
    from encoding.surface import flat_offsets, load_mesh

    mesh = load_mesh("fsaverage5")
    c = cortex.projected_cortex(mni["data"], mni["study"], mesh)
    data = c.data
    assert len(c.vertex) >= 20 and set(c.hemi) == {"left", "right"}
    xyz = mni["ijk"] @ FSL_2MM[:3, :3].T + FSL_2MM[:3, 3]
    fitted = mni["stationary"]
    for h in ("left", "right"):
        rows = np.flatnonzero((c.hemi == h) & data.stationary)
        mid = mesh[h].midthickness[c.vertex[rows]]
        for row, at in zip(rows, mid):
            same = fitted & (mni["best"] == data.best_space[row])
            assert np.linalg.norm(xyz[same] - at, axis=1).min() < 6.0, (h, c.vertex[row], data.best_space[row])
            # and its ROI is that of a voxel as near
            assert np.linalg.norm(xyz[mni["roi"] == data.roi[row]] - at, axis=1).min() < 6.0
        # the projected r is a weighted mean of fitted voxels' r: within their range
        assert (data.test_r[rows] >= mni["test_r"][fitted].min() - 1e-6).all()
        assert (data.test_r[rows] <= mni["test_r"][fitted].max() + 1e-6).all()
    # the flat positions are those of the vertices on the side-by-side patch
    shift = flat_offsets(mesh)
    for h in ("left", "right"):
        on = c.hemi == h
        np.testing.assert_allclose(data.x[on], mesh[h].flat[c.vertex[on], 0] + shift[h])


def test_figures_job_draws_an_mni_study_on_the_flat_cortex(mni):
    summary = json.loads((mni["out"] / "figures.json").read_text())
    assert summary["cortex"]["mesh"] == "fsaverage5" and "vol_to_surf" in summary["cortex"]["source"]
    for name in ("flat_accuracy.png", "flat_best_layer.png"):
        image = read_png(mni["out"] / name)
        assert image.shape[1] > 600 and image.var() > 1e-3, name
