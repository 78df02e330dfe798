"""``p2v egomotion keypoints``: keypoint matching with known correspondences (the seed's Fig. 2.4 analogue).

::

    p2v egomotion keypoints --net egomotion=P/egomotion/caffenet.pt --net sfa=Q/caffenet.pt --random --out K

writes ``K/keypoints.csv`` (one row per network, layer, dataset and warp size),
``K/keypoints.json`` (settings, networks, notes: which fallbacks were taken,
whether the ImageNet AlexNet was absent) and ``K/keypoints.png`` + ``.svg``
(one figure). The protocol is :mod:`features.egomotion.keypoints`; the folder
is written atomically, after every input was checked.
"""
from __future__ import annotations

import re
import time
from pathlib import Path

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from p2v.egomotion.files import find_weights, say, write_csv, write_json

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def _parse_net(spec: str) -> tuple[str, Path]:
    """``NAME=PATH`` -> (name, the caffenet.pt it names: ``files.find_weights``, so a method folder counts)."""
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise InputError(f"--net expects NAME=PATH, got {spec!r}")
    if not _NAME.match(name):
        raise InputError(f"--net name {name!r}: use letters, digits and _.+- (it names a line of the figure)")
    try:
        file = find_weights(Path(path), ("caffenet.pt",))
    except InputError as exc:
        raise InputError(f"--net {name}: {exc}") from None
    return name, file


def _sizes(text: str) -> list[float]:
    try:
        sizes = sorted({float(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise InputError(f"--warp-sizes expects comma-separated numbers, got {text!r}") from None
    if not sizes or any(not 0 <= s <= 2 for s in sizes):
        raise InputError(f"--warp-sizes must lie in [0, 2] (1 is the largest designed warp), got {text!r}")
    return sizes


def _check_inputs(a) -> tuple[list[tuple[str, Path]], list[float]]:
    """Every cheap check, before any network is loaded or image read."""
    from features.egomotion.correspondences import MARGIN, WARP_PHOTOS

    if Path(a.out).exists() and not a.force:
        raise InputError("already exists; pass --force to overwrite", a.out)
    nets = [_parse_net(s) for s in a.net or []]
    names = [n for n, _ in nets] + (["random"] if a.random else [])
    if not names:
        raise InputError("no network: give --net NAME=PATH (a caffenet.pt) and/or --random")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"network name(s) used twice: {', '.join(twice)} (--random is named 'random')")
    sizes = _sizes(a.warp_sizes)
    if a.keypoints < 1 or a.warps_per_photo < 1:
        raise InputError("--keypoints and --warps-per-photo must be at least 1")
    if not 1 <= a.photos <= len(WARP_PHOTOS):
        raise InputError(f"--photos must be 1 to {len(WARP_PHOTOS)} (the library's colour photos)")
    if a.grid_step <= 0:
        raise InputError("--grid-step must be positive (pixels)")
    if a.side < 99:
        raise InputError(f"--side must be at least 99: conv4 needs units beyond the {MARGIN}-pixel margin")
    if not 0 < a.threshold < 1:
        raise InputError("--threshold is a fraction of the image diagonal, in (0, 1)")
    return nets, sizes


def keypoints_command(a) -> None:
    from encoding.base.hardware import resolve_device
    from features.egomotion import correspondences as cs
    from features.egomotion import keypoints as kp
    from features.egomotion.keypoints_figure import save_keypoint_figure

    nets, sizes = _check_inputs(a)
    device = str(resolve_device(a.device))
    started = time.perf_counter()
    trunks = [kp.caffenet_file_trunk(name, path) for name, path in nets]
    if a.random:
        trunks.append(kp.random_trunk(a.seed))
    notes = [kp.SEED_REPORTED,
             "Here: the same photo under a known homography (warps) and the Middlebury stereo pair, not PASCAL "
             "instances; error = distance / image diagonal (the chapter does not define its normalisation)."]
    try:
        trunks.append(kp.imagenet_alexnet_trunk())
        absent = None
    except InputError as exc:  # never downloaded: the run goes on without it and says so
        absent = f"ImageNet weights absent, no ImageNet network: {exc}"
        say(f"note: {absent}")
    for t in trunks:
        say(f"network {t.name}: {t.source}")

    photos = cs.warp_photos(a.side, cs.WARP_PHOTOS[: a.photos])
    pairs = cs.warp_pairs(photos, sizes, a.keypoints, a.warps_per_photo, a.seed)
    pairs.append(cs.stereo_pair(a.keypoints, a.side))
    say(f"pairs: {len(pairs) - 1} warps of {len(photos)} photos at sizes {sizes}, and the stereo pair "
        f"({len(pairs[-1].points_a)} keypoints of valid disparity); up to {a.keypoints} keypoints each")
    errors = []
    for trunk in trunks:
        errors += kp.evaluate_trunk(trunk, pairs, kp.LAYERS, a.grid_step, device, progress=not a.quiet)
    rows = kp.summarise(errors, a.threshold)
    seconds = time.perf_counter() - started
    _print_rows(rows)
    say(kp.SEED_REPORTED)
    run_note = (f"{len(photos)} photos x {len(sizes)} warp sizes x {a.warps_per_photo} warps and the stereo pair; up to "
                f"{a.keypoints} Harris keypoints per pair; B sampled every {a.grid_step:g} px; smaller side {a.side} px; "
                f"seed {a.seed}; {seconds:.0f} s on {device}.")
    figure_notes = notes + [run_note] + (
        ["ImageNet weights absent (no AlexNet file in the torch hub cache; nothing is downloaded): "
         "no ImageNet network."] if absent else [])
    notes += [run_note] + ([absent] if absent else [])

    settings = {
        "command": "keypoints", "seed": a.seed, "device": device, "side": a.side, "layers": list(kp.LAYERS),
        "warp_sizes": sizes, "warps_per_photo": a.warps_per_photo, "photos": list(photos),
        "keypoints_per_pair": a.keypoints, "margin": cs.MARGIN, "grid_step": a.grid_step, "threshold": a.threshold,
        "keypoint_detector": "Harris corners (skimage.feature.corner_harris, sigma 1.5; corner_peaks min_distance 5)",
        "descriptor": "trunk ReLU output bilinearly sampled at the keypoint (pixel -> unit by the layer's receptive-"
                      "field start and jump), L2-normalised",
        "matching": f"nearest (cosine) of B's descriptors bilinearly sampled every {a.grid_step} px over the span "
                    "of its units' centres",
        "error": "Euclidean distance between predicted and true location / image diagonal",
        "chance": "expected error of a uniformly random grid point of B",
        "stereo": "skimage.data.stereo_motorcycle: left (x, y) = right (x - d, y); keypoints with finite disparity "
                  "varying by <= 2 px in the 5x5 window (no depth edge)",
    }
    networks = [{"name": t.name, "source": t.source, **t.info} for t in trunks]
    with atomic_directory(a.out, force=a.force) as tmp:
        write_csv(tmp / "keypoints.csv", [r.to_dict() for r in rows])
        write_json(tmp / "keypoints.json", {"settings": settings, "networks": networks, "notes": notes,
                                            "imagenet_absent": absent is not None,
                                            "seconds": round(seconds, 1)})
        save_keypoint_figure(rows, [tmp / "keypoints.png", tmp / "keypoints.svg"], figure_notes)
    say(f"wrote {a.out} ({seconds:.0f} s)")


def _print_rows(rows) -> None:
    say(f"{'network':<18} {'layer':<6} {'dataset':<7} {'size':>5} {'kp':>5} {'mean':>7} {'sem':>7} {'median':>7} "
        f"{'within':>7} {'chance':>7}")
    for r in rows:
        size = "" if r.warp_size is None else f"{r.warp_size:g}"
        sem = "" if r.error_sem_pairs is None else f"{r.error_sem_pairs:.4f}"
        say(f"{r.network:<18} {r.layer:<6} {r.dataset:<7} {size:>5} {r.n_keypoints:>5} {r.error_mean:7.4f} {sem:>7} "
            f"{r.error_median:7.4f} {r.fraction_within:7.3f} {r.chance_mean:7.3f}")
