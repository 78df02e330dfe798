"""Motion-trained features in the encoding model: an egomotion CaffeNet beside random (and ImageNet) weights.

From a weights file that ``p2v egomotion pretrain --data natural`` wrote (``P/egomotion/caffenet.pt``, its
conv1-conv5 trained by egomotion, fc6-fc8 random, as its sidecar ``caffenet.json`` says), the whole chain
on the demo's synthetic study:

1. ``p2v simulate --preset small`` (the study ``p2v demo`` builds), unless ``--study S`` is given;
2. per weight set, ``p2v extract --model caffenet --weights ...`` into its own store and ``p2v fit`` over
   its seven layers: Egomotion (the file), Random (``--weights random``, seed 0, what ``p2v extract --model
   caffenet`` does without weights), and ImageNet where its weights are on this machine (``--imagenet
   FILE``, a CaffeNet state_dict; by default torchvision's AlexNet if it is in the torch hub cache),
   otherwise one line saying it is absent;
3. one ``p2v report`` over the fits: per ROI and weight set, % significant voxels, mean % explained
   variance and % of explainable variance, mean ± sd over the report's bootstrap; beside it, where each
   set's best layers fall.

It writes under ``--out DIR``: ``study/`` (if simulated), ``features_<set>/``, ``fit_<set>/``, ``report/``
and ``comparison/`` (``comparison.md``: the weight sets, the table, the best layers, the commands and the
times; ``comparison.json``; ``best_layer.md``/``.csv``). The code is :mod:`p2v.weight_sets`.

Usage::

    python bench/egomotion_encoding.py --weights P/egomotion/caffenet.pt --out DIR
    python bench/egomotion_encoding.py --weights P/egomotion/caffenet.pt --study demo_out/study --out DIR

On 2 CPU cores (AMD EPYC): about 5 CPU minutes at ``--preset small`` (7 minutes wall beside other jobs),
about one at ``--preset tiny``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="egomotion_encoding.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, type=Path,
                   help="the egomotion CaffeNet state_dict, e.g. P/egomotion/caffenet.pt")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--study", type=Path, default=None, help="an existing study (default: simulate --preset into DIR/study)")
    p.add_argument("--preset", default="small", choices=["paper", "small", "tiny"])
    p.add_argument("--seed", type=int, default=0, help="of the simulated study, the fits and the report's bootstrap")
    p.add_argument("--random-seed", type=int, default=0, help="seed of the random CaffeNet (p2v extract --seed)")
    p.add_argument("--imagenet", default="auto",
                   help="auto (torchvision's ImageNet AlexNet if cached), none, or a CaffeNet ImageNet state_dict file")
    p.add_argument("--layers", default=None, help="restrict the layers, e.g. conv3,fc6 (default: all seven)")
    p.add_argument("--n-bootstrap", type=int, default=1000)
    p.add_argument("--device", default="cpu")
    p.add_argument("--force", action="store_true", help="redo every step into an existing DIR")
    return p.parse_args(argv)


def run(a: argparse.Namespace):
    from encoding.base.errors import InputError
    from encoding.base.hardware import cpu_model, thread_settings
    from p2v.simulate import simulate_preset
    from p2v.weight_sets import WeightSet, check_weight_sets, compare_weight_sets, imagenet_weight_set

    layers = [s.strip() for s in a.layers.split(",") if s.strip()] if a.layers else None
    if not a.weights.is_file():
        raise InputError("weights file does not exist", a.weights)
    if a.out.exists() and not a.force:
        raise InputError("already exists; pass --force to redo it", a.out)
    imagenet = imagenet_weight_set(a.imagenet)
    weight_sets = [WeightSet("Egomotion", "caffenet", str(a.weights)),
                   WeightSet("Random", "caffenet", "random", seed=a.random_seed)]
    absent = []
    if isinstance(imagenet, WeightSet):
        weight_sets.append(imagenet)
    else:
        absent.append(imagenet)
    check_weight_sets(weight_sets, layers)  # a file that does not fit fails here, before anything is written
    machine = {"cpu": cpu_model(), "torch_threads": thread_settings()["torch_threads"]}
    study, prior = a.study, []
    if study is None:
        study = a.out / "study"
        argv = ["simulate", "--preset", a.preset, "--seed", str(a.seed), "--out", str(study)]
        print(f"== p2v {' '.join(argv)}")
        start = time.perf_counter()
        simulate_preset(preset=a.preset, seed=a.seed, out=study, device=a.device, force=a.force)
        prior.append((argv, time.perf_counter() - start))
    comparison = compare_weight_sets(study, weight_sets, a.out, layers=layers, absent=absent,
                                     n_bootstrap=a.n_bootstrap, seed=a.seed, device=a.device, force=a.force,
                                     machine=machine, prior_steps=prior)
    print(f"\n== finished in {comparison.seconds['total']:.1f} s\n")
    print((a.out / "comparison" / "comparison.md").read_text())
    return comparison


def main(argv: list[str] | None = None) -> int:
    from encoding.base.errors import InputError

    a = parse_args(argv)
    try:
        run(a)
    except InputError as exc:
        print(f"egomotion_encoding.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
