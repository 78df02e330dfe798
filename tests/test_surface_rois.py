"""The ROI forms of ``p2v import --surface`` that docs/surface.md documents beside ``.label`` and ``.annot:LABEL``:
GIFTI ``.label.gii:LABEL`` ROIs, per-vertex masks (``.npy``, GIFTI, MGH: their nonzero vertices), and ``--overlap
first|drop`` over both hemispheres. The hand-over is tests/test_surface_import.py's."""
from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from encoding.study import load_study
from p2v.cli import main
from test_surface_import import N, argv, handover, write_label  # noqa: F401  (handover: the fixture)

pytest.importorskip("nilearn")  # the flat positions come from nilearn's fsaverage5


def write_gifti_labels(path, codes: np.ndarray, names: list[str]):
    """A GIFTI label file: one int32 code per vertex, key k named ``names[k]`` in its label table."""
    table = nib.gifti.GiftiLabelTable()
    for key, name in enumerate(names):
        label = nib.gifti.GiftiLabel(key=key, red=key / len(names), green=0.5, blue=0.5, alpha=1.0)
        label.label = name
        table.labels.append(label)
    array = nib.gifti.GiftiDataArray(codes.astype(np.int32), intent="NIFTI_INTENT_LABEL", datatype="NIFTI_TYPE_INT32")
    nib.save(nib.gifti.GiftiImage(labeltable=table, darrays=[array]), path)
    return path


def roi_vertices(study, roi: str, hemi: str) -> list[int]:
    inside = (np.asarray(study.roi) == roi) & (np.asarray(study.voxels["hemi"]).astype(str) == hemi)
    return sorted(np.asarray(study.voxels["vertex"]).astype(int)[inside].tolist())


def test_gifti_label_and_mask_rois_are_exactly_their_vertices(handover):
    """``.label.gii:PPA`` is PPA's vertices and not its neighbour label's; a mask is its nonzero vertices (negative
    values count, zeros and NaN do not) whatever its format; a vertex index in both hemispheres is two vertices,
    not an overlap."""
    h, root = handover, handover["root"]
    ppa = {"left": [100, 101, 5000], "right": [6000]}
    for side, prefix in (("left", "lh"), ("right", "rh")):
        codes = np.zeros(N, np.int32)
        codes[ppa[side]] = 2
        codes[[102, 103]] = 1  # another label of the same file
        write_gifti_labels(root / f"{prefix}.rois.label.gii", codes, ["unknown", "LO", "PPA"])
    mask = np.zeros(N, np.float32)
    mask[[300, 301]], mask[302], mask[[303, 304]] = 1.0, -0.5, np.nan  # NaN: outside, as nan_to_num reads it
    np.save(root / "lh.EBA.npy", mask)
    right = np.zeros(N, np.float32)
    right[[400, 8000]] = 3.0
    nib.save(nib.gifti.GiftiImage(darrays=[nib.gifti.GiftiDataArray(right, datatype="NIFTI_TYPE_FLOAT32")]),
             root / "rh.EBA.func.gii")
    ofa = np.zeros(N, np.float32)
    ofa[[41, 500]] = 1.0  # 41 is also a left FFA vertex: another hemisphere, no overlap
    nib.save(nib.MGHImage(ofa[:, None, None], np.eye(4)), root / "rh.OFA.mgz")
    rois = [f"PPA={root / 'lh.rois.label.gii'}:PPA,{root / 'rh.rois.label.gii'}:PPA",
            f"EBA={root / 'lh.EBA.npy'},{root / 'rh.EBA.func.gii'}", f"OFA={root / 'rh.OFA.mgz'}",
            f"FFA={root / 'lh.rois.annot'}:FFA,{root / 'rh.rois.annot'}:FFA"]
    assert main(argv(h, root / "S", **{"--roi": rois})) == 0
    study = load_study(root / "S")
    assert study.rois == ["PPA", "EBA", "OFA", "FFA"]
    expected = {("PPA", "left"): ppa["left"], ("PPA", "right"): ppa["right"], ("EBA", "left"): [300, 301, 302],
                ("EBA", "right"): [400, 8000], ("OFA", "left"): [], ("OFA", "right"): [41, 500],
                ("FFA", "left"): sorted(h["ffa"]["left"].tolist()), ("FFA", "right"): sorted(h["ffa"]["right"].tolist())}
    for (roi, side), vertices in expected.items():
        assert roi_vertices(study, roi, side) == vertices, (roi, side)
    assert json.loads((root / "S" / "study.json").read_text())["roi_overlap"]["vertices"] == 0


@pytest.mark.parametrize("rule, order", [("first", ("V1", "FFA")), ("first", ("FFA", "V1")), ("drop", ("V1", "FFA"))])
def test_overlap_first_gives_shared_vertices_to_the_roi_listed_first_and_drop_leaves_them_out(handover, capsys,
                                                                                              rule, order):
    """Left V1 made to share vertices 40 and 9000 with left FFA: ``--overlap first`` gives them to whichever ROI
    is listed first (both orders), ``drop`` to neither; every other vertex stays in its ROI, the right hemisphere's
    included, and study.json records the rule and the count."""
    h, root = handover, handover["root"]
    shared = [40, 9000]
    write_label(root / "lh.V1.label", [*h["v1"]["left"], *shared])
    spec = {"V1": f"V1={root / 'lh.V1.label'},{root / 'rh.V1.label'}",
            "FFA": f"FFA={root / 'lh.rois.annot'}:FFA,{root / 'rh.rois.annot'}:FFA"}
    assert main(argv(h, root / "S", **{"--roi": [spec[name] for name in order], "--overlap": [rule]})) == 0
    study = load_study(root / "S")
    owner = order[0] if rule == "first" else None
    for roi, own in (("V1", h["v1"]), ("FFA", h["ffa"])):
        left = sorted(set(own["left"].tolist()) - set(shared)) + (shared if roi == owner else [])
        assert roi_vertices(study, roi, "left") == sorted(left), roi
        assert roi_vertices(study, roi, "right") == sorted(own["right"].tolist()), roi
    record = json.loads((root / "S" / "study.json").read_text())["roi_overlap"]
    assert record["rule"] == rule and record["vertices"] == len(shared)
    assert sum(record["shared"].values()) == len(shared)
    kept = "given to the ROI listed first" if rule == "first" else "left out"
    assert f"2 vertex(es) lie in more than one ROI: {kept} (--overlap {rule})" in capsys.readouterr().out
