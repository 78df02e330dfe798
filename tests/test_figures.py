"""Flatmaps: PNGs with content, a layer gradient that shows, outlines on the squares' edges, NIfTI maps."""
from __future__ import annotations

import io
import json
from pathlib import Path

import matplotlib
import nibabel as nib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402

from encoding.viz.flatmaps import plot_accuracy_map, plot_layer_map, roi_outlines  # noqa: E402
from encoding.viz.colours import NOT_FITTED_GREY, layer_alpha, layer_palette
from encoding.viz.flatmap_data import flatmap_data  # noqa: E402
from encoding.fit import load_fit  # noqa: E402
from encoding.study import Study, save_study  # noqa: E402
from encoding.viz.fit_figures import write_figures  # noqa: E402

from encoding import stats  # noqa: E402
from fake_fit import write_fake_fit  # noqa: E402

SPACES = ["conv1", "conv2", "conv3", "conv4", "conv5", "fc6", "fc7"]
# ROIs left to right (posterior -> anterior), each a 6x5 patch; the layer gradient follows x.
ROI_LAYER = {"V1": "conv1", "V2": "conv2", "V4": "conv4", "LO": "fc6", "PPA": "fc7"}
PATCH_W, PATCH_H, GAP = 6, 5, 3


def layout():
    roi, x, y = [], [], []
    for p, name in enumerate(ROI_LAYER):
        for r in range(PATCH_H):
            for c in range(PATCH_W):
                roi.append(name)
                x.append(p * (PATCH_W + GAP) + c)
                y.append(r + (p % 2))  # stagger the patches a little
    return np.array(roi, dtype=object), np.array(x, float), np.array(y, float)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """A study with a mask and a fit whose best layer runs conv1 (left) -> fc7 (right)."""
    root = tmp_path_factory.mktemp("figures")
    roi, x, y = layout()
    v = len(roi)
    ijk = np.stack([x.astype(int), y.astype(int), np.zeros(v, int)], axis=1)
    shape = (int(x.max()) + 1, int(y.max()) + 1, 2)
    mask = np.zeros(shape, np.uint8)
    mask[tuple(ijk.T)] = 1
    affine = np.diag([1.5, 1.5, 2.0, 1.0])
    study = Study(
        name="fake", subject="", rois=list(ROI_LAYER),
        stimuli_train=np.zeros((4, 4, 4, 3), np.uint8), stimuli_test=np.zeros((3, 4, 4, 3), np.uint8),
        responses_train=np.zeros((2, 4, v), np.float32), responses_test=np.zeros((2, 3, v), np.float32),
        voxels={"voxel": np.arange(v), "roi": roi, "x": x, "y": y, "i": ijk[:, 0], "j": ijk[:, 1], "k": ijk[:, 2]},
        mask=nib.Nifti1Image(mask, affine),
    )
    save_study(study, root / "S")
    rng = np.random.default_rng(0)
    n_test = 126
    cutoff = stats.r_threshold(n_test, p=1e-3)
    test_r = rng.uniform(0.0, 0.7, v)
    stationary = rng.random(v) < 0.85
    stationary[0] = False  # V1's corner voxel: grey in both maps
    centre = probe_voxels(roi, x, y)
    test_r[list(centre.values())] = 0.65  # opaque at every probe
    stationary[list(centre.values())] = True
    test_r[1] = 0.7  # the brightest voxel: top of the accuracy scale
    stationary[1] = True
    significant = stationary & (test_r > cutoff)
    best = np.array([ROI_LAYER[r] for r in roi], dtype=object)
    fit = write_fake_fit(root / "FIT", root / "S", roi, stationary, test_r, best, significant, SPACES, rng, n_test)
    paths = write_figures(fit, root / "FIG")
    print(f"figures written to {paths.out}")
    return dict(root=root, fit=fit, paths=paths, roi=roi, x=x, y=y, ijk=ijk, test_r=test_r,
                stationary=stationary, significant=significant, centre=centre, shape=shape, affine=affine)


def probe_voxels(roi, x, y) -> dict[str, int]:
    """Per ROI, the voxel in column 1 of the top row: inside the patch, clear of the centred label."""
    out = {}
    for name in ROI_LAYER:
        idx = np.flatnonzero(roi == name)
        top = idx[y[idx] == y[idx].max()]
        out[name] = int(top[np.argsort(x[top])[1]])
    return out


def read_png(path: Path) -> np.ndarray:
    return mpimg.imread(path)[..., :3]


def pixel_of(fig, x: float, y: float, height: int) -> tuple[int, int]:
    """(row, col) in the saved PNG of data point (x, y)."""
    px, py = fig.axes[0].transData.transform((x, y))
    return int(round(height - py)), int(round(px))


def test_pngs_have_size_and_content(fake):
    for path in (fake["paths"].accuracy_png, fake["paths"].layer_png):
        image = read_png(path)
        assert image.shape[1] == 9 * 150 and image.shape[0] >= 3 * 150  # figsize 9 in wide at 150 dpi
        not_white = (image < 0.97).any(axis=2)
        assert not_white.mean() > 0.1
        rgb = (image * 255).round().astype(np.int64).reshape(-1, 3)
        distinct = np.unique(rgb[:, 0] * 65536 + rgb[:, 1] * 256 + rgb[:, 2])
        assert len(distinct) > 50
        assert path.with_suffix(".svg").read_text().startswith("<?xml")


def redraw(fake, kind: str):
    """The figure write_figures saved, drawn again at its dpi so transData maps onto the PNG's pixels."""
    data = flatmap_data(load_fit(fake["fit"]), fake["x"], fake["y"], rois=list(ROI_LAYER))
    name = fake["fit"].name
    if kind == "layer":
        fig = plot_layer_map(data, title=f"{name}: best space per voxel")
    else:
        fig = plot_accuracy_map(data, title=f"{name}: prediction accuracy (test r)")
    fig.set_dpi(150)
    fig.savefig(io.BytesIO(), dpi="figure", format="png")  # runs the layout
    return fig


def test_layer_map_shows_the_gradient(fake):
    fig, image = redraw(fake, "layer"), read_png(fake["paths"].layer_png)
    palette = layer_palette(SPACES)
    colours = {}
    for name, v in fake["centre"].items():
        row, col = pixel_of(fig, fake["x"][v], fake["y"][v], image.shape[0])
        # a 5x5 patch inside the probe voxel's square
        patch = image[row - 2 : row + 3, col - 2 : col + 3].reshape(-1, 3)
        colours[name] = np.median(patch, axis=0)
    for name, colour in colours.items():
        expected = palette[SPACES.index(ROI_LAYER[name]), :3]
        nearest = int(np.argmin(np.abs(palette[:, :3] - colour).sum(axis=1)))
        assert SPACES[nearest] == ROI_LAYER[name], (name, colour, expected)
    # conv1 on the left is blue, fc7 on the right is red, whatever the palette says
    left, right = colours["V1"], colours["PPA"]
    assert left[2] > left[0] + 0.3 and right[0] > right[2] + 0.3
    # ordered along x: the colour index rises from left to right
    order = [int(np.argmin(np.abs(palette[:, :3] - colours[n]).sum(axis=1))) for n in ROI_LAYER]
    assert order == sorted(order)


def test_grey_where_not_fitted_and_accuracy_scale(fake):
    for kind in ("layer", "accuracy"):
        fig, image = redraw(fake, kind), read_png(getattr(fake["paths"], f"{kind}_png"))
        row, col = pixel_of(fig, fake["x"][0], fake["y"][0], image.shape[0])
        # an opaque square's inside pixel: the 8-bit PNG holds each channel as k / 255, rounded (Agg)
        # or, at worst, truncated: <= 1/255
        np.testing.assert_allclose(image[row, col], NOT_FITTED_GREY[:3], rtol=0, atol=1 / 255)
    accuracy = image
    row, col = pixel_of(fig, fake["x"][1], fake["y"][1], accuracy.shape[0])
    top = matplotlib.colormaps["viridis"](1.0)[:3]  # test r 0.7 = top of the scale (0.7 / 0.7 = 1: exact)
    np.testing.assert_allclose(accuracy[row, col], top, rtol=0, atol=1 / 255)  # 8-bit PNG, as above


def test_opacity_reaches_one_at_the_cutoff():
    r = np.array([-0.2, 0.0, 0.1, 0.2, 0.3, 0.5])
    sig = np.array([False, False, False, False, True, True])
    # one float64 division (0.1 / 0.2 is exactly 0.5), then clip and where: <= 1 ulp
    np.testing.assert_allclose(layer_alpha(r, sig, 0.2), [0.0, 0.0, 0.5, 1.0, 1.0, 1.0], rtol=2.0 ** -52, atol=0)
    np.testing.assert_allclose(layer_alpha(r, np.ones(6, bool), 0.2), 1.0, rtol=0, atol=0)  # where's 1.0


def test_outlines_run_along_the_square_edges():
    roi, x, y = layout()
    x, y = 2.0 * x + 10, 2.0 * y - 3  # pitch 2, offset grid
    outlines = roi_outlines(x, y, roi, list(ROI_LAYER), pitch=2.0)
    for name in ROI_LAYER:
        inside = roi == name
        points = np.vstack(outlines[name])
        assert len(outlines[name]) == 1  # one closed boundary per rectangular patch
        # float64 on a grid of quarter pitches, the 0.5 level midway between 0 and 1: dyadic and exact
        # in practice; allow a few roundings of coordinates <= 100
        edge = 8 * 2.0 ** -52 * 100
        np.testing.assert_allclose(points.min(axis=0), [x[inside].min() - 1, y[inside].min() - 1], rtol=0, atol=edge)
        np.testing.assert_allclose(points.max(axis=0), [x[inside].max() + 1, y[inside].max() + 1], rtol=0, atol=edge)


def test_nifti_maps_at_ijk(fake):
    acc = nib.load(fake["paths"].accuracy_nifti)
    layer = nib.load(fake["paths"].layer_nifti)
    for image in (acc, layer):
        np.testing.assert_allclose(image.affine, fake["affine"], rtol=2.0 ** -24, atol=0)  # the header's float32 sform
        assert image.shape == fake["shape"]
    acc, layer = np.asarray(acc.dataobj), np.asarray(layer.dataobj)
    for v, (i, j, k) in enumerate(fake["ijk"]):
        if fake["stationary"][v]:
            # TSV floats are repr (exact); the NIfTI map is float32: one rounding, <= u relative
            assert acc[i, j, k] == pytest.approx(fake["test_r"][v], rel=2.0 ** -24, abs=0)
            assert SPACES[layer[i, j, k] - 1] == ROI_LAYER[fake["roi"][v]]
        else:
            assert np.isnan(acc[i, j, k]) and layer[i, j, k] == 0
    assert np.isnan(acc[:, :, 1]).all() and (layer[:, :, 1] == 0).all()  # outside the voxels
    summary = json.loads((fake["paths"].out / "figures.json").read_text())
    assert summary["layer_codes"] == {s: k + 1 for k, s in enumerate(SPACES)}
    assert summary["n_fitted"] == int(fake["stationary"].sum())


def test_cli_figures_refuses_existing_out(fake, capsys):
    from p2v.cli import main

    assert main(["figures", "--fit", str(fake["fit"]), "--out", str(fake["paths"].out)]) == 2
    assert "already exists" in capsys.readouterr().err
