"""``p2v demo``: the whole Pixels-to-Voxels analysis on a synthetic study.

The same steps a user runs by hand (see README "The core of a job"):
simulate -> extract AlexNet, Gabor, categories -> fit ConvNet and Baseline ->
ROI report -> flatmaps -> voxel tuning -> the page. Each step writes its own
directory under ``out``; the demo prints where each is, the headline table,
and the headline table beside the seed's Table 9.1
(:func:`encoding.report.seed_comparison.seed_comparison`), and ends with the path of
the page (``page/index.html``, :mod:`encoding.page.analysis_page`) that shows it all.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from encoding.report.seed_comparison import seed_comparison


DEMO_PRESETS = ("paper", "small", "tiny")  # nsd is simulate-only (see run_demo)


def run_demo(out: str | Path = "demo_out", preset: str = "small", seed: int = 0, weights: str = "random",
             device: str = "cpu", force: bool = False, tuning_images: int = 2000,
             space: str = "sheet") -> dict[str, Path]:
    """Run every step into ``out``; return the directory of each step."""
    import shutil

    from encoding.base.errors import InputError
    from encoding.page.analysis_page import write_page
    from encoding.report.write import write_report
    from features.extract import extract_study
    from encoding.viz.fit_figures import write_figures
    from p2v.fit.pipeline import fit_study
    from p2v.simulate import simulate_preset
    from p2v.tuning import run_tuning

    if preset not in DEMO_PRESETS:  # before anything is written
        raise InputError(f"p2v demo runs the presets {', '.join(DEMO_PRESETS)}, not {preset!r}: at nsd's 10,000 images "
                         "the seven-layer fit takes hours on a few cores (one layer ~26 min on 2, measured); run its "
                         "steps: p2v simulate --preset nsd, p2v extract --dtype float16, then p2v fit --estimate first")
    out = Path(out)
    if out.exists():
        if not force:
            raise InputError("already exists; pass --force to overwrite", out)
        shutil.rmtree(out)
    out.mkdir(parents=True)
    paths = {name: out / name for name in (
        "study", "features_alexnet", "features_gabor", "features_categories",
        "fit_convnet", "fit_baseline", "report", "figures", "tuning", "page")}
    clock, t0 = {}, time.perf_counter()

    def step(name, fn, *args, **kwargs):
        print(f"\n== {name}")
        start = time.perf_counter()
        fn(*args, **kwargs)
        clock[name] = time.perf_counter() - start

    step("simulate", simulate_preset, preset=preset, seed=seed, out=paths["study"], weights=weights, device=device,
         space=space)
    step("extract alexnet", extract_study, study=paths["study"], model="alexnet", out=paths["features_alexnet"],
         weights=weights, seed=seed, device=device)
    step("extract gabor", extract_study, study=paths["study"], model="gabor", out=paths["features_gabor"], device=device)
    step("extract categories", extract_study, study=paths["study"], model="categories",
         out=paths["features_categories"])
    step("fit ConvNet", fit_study, study=paths["study"], feature_stores=[paths["features_alexnet"]],
         out=paths["fit_convnet"], device=device, seed=seed)
    step("fit Baseline", fit_study, study=paths["study"],
         feature_stores=[paths["features_gabor"], paths["features_categories"]],
         out=paths["fit_baseline"], device=device, seed=seed)
    step("report", write_report, fits=[paths["fit_convnet"], paths["fit_baseline"]], out=paths["report"],
         labels=["ConvNet", "Baseline"], seed=seed)
    step("figures", write_figures, fit=paths["fit_convnet"], out=paths["figures"])
    step("tuning", run_tuning, fit=paths["fit_convnet"], out=paths["tuning"], n_images=tuning_images,
         device=device, seed=seed)
    step("page", write_page, fits=[paths["fit_convnet"], paths["fit_baseline"]], out=paths["page"],
         labels=["ConvNet", "Baseline"], report=paths["report"], figures=[paths["figures"]], tuning=[paths["tuning"]],
         command=f"p2v page --fit {paths['fit_convnet']} --fit {paths['fit_baseline']} --labels ConvNet,Baseline "
                 f"--report {paths['report']} --figures {paths['figures']} --tuning {paths['tuning']} "
                 f"--out {paths['page']}")

    total = time.perf_counter() - t0
    print("\n== pixels2voxels demo finished in %.1f s" % total)
    weights_note = ("seeded random AlexNet weights (ImageNet weights are not used: none are available offline)"
                    if weights == "random" else f"AlexNet weights: {weights}")
    print(f"weights used: {weights_note}")
    for name, path in paths.items():
        print(f"  {name:<20} {path}")
    table = paths["report"] / "table.md"
    if table.is_file():
        print("\nHeadline table (ROI x model):\n")
        print(table.read_text())
        print("Beside the seed's Table 9.1 (ours (seed), bootstrap means):\n")
        print(seed_comparison(json.loads((paths["report"] / "report.json").read_text())))
    for name, seconds in clock.items():
        print(f"  {name:<20} {seconds:7.1f} s")
    print(f"\nThe analysis on one page (open it in a browser): {(paths['page'] / 'index.html').resolve()}")
    return paths
