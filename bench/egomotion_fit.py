"""How many finetuning iterations a network needs to fit its labelled digits: scratch, or a head on a frozen BCNN.

The measurement behind ``features.egomotion.budgets.finetune_iterations``, for every method alike. Without
``--pretrained`` the whole BCNN-F500-D-Op is trained from scratch by ``evaluate.train_scratch``; with
``--pretrained DIR`` (a pretrain method folder or snapshot with ``bcnn.pt``) the ``F500-D-Op`` head is trained on
the frozen, RMS-scaled BCNN features by ``evaluate.finetune_frozen``, as ``p2v egomotion finetune`` trains them
under the seed's protocol (SGD, momentum 0.9, weight decay 5e-4, a constant 0.01, batch 125): one run to the
largest count of ``--iterations``, the errors of the smaller counts read off it on the way (what runs of those
counts, seeded alike, give).

While the counts are chosen only the training error (on the labelled digits themselves) is printed. The count
chosen is the smallest whose training error is within ``--within`` points of the lowest over the counts; only
then is the test error printed (first 2,000 test digits), at that count and at the rule's count
(``finetune_iterations``), so a longer run is judged by what the rule cannot see but never chosen by it:

    python bench/egomotion_fit.py --mnist ../shared/data/mnist --labels 1000 --iterations 100,200,400,800
    python bench/egomotion_fit.py --mnist ../shared/data/mnist --pretrained RUN/pretrain/egomotion --labels 10000 \\
        --iterations 820,1640,3280

One labelled set per call: run ``--run R``'s of ``p2v egomotion finetune`` (the first ``--labels`` of
``evaluate.balanced_order`` with seed ``1000 R``, the network seeded ``1000 R + labels``, as ``evaluate_digits``
seeds its run R), float32; the CPU is printed first.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from encoding.base.hardware import cpu_model
from features.egomotion.budgets import finetune_iterations, get_budget, get_protocol
from features.egomotion.digits_evaluate import Training, balanced_order, extract_features, finetune_frozen, train_scratch
from features.egomotion.state_dicts import load_state
from features.egomotion.digits_data import load_digit_data
from features.egomotion.networks import digit_bcnn
from p2v.egomotion.files import find_weights


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mnist", required=True, help="folder of the MNIST IDX files")
    p.add_argument("--pretrained", type=Path, default=None, help="a pretrained folder (bcnn.pt): train its head only")
    p.add_argument("--labels", type=int, default=1000)
    p.add_argument("--iterations", default="100,200,300", help="comma-separated iteration counts")
    p.add_argument("--budget", default="quick", choices=["quick", "paper"], help="whose rule to compare with")
    p.add_argument("--within", type=float, default=0.1, help="points of training error that count as no better")
    p.add_argument("--run", type=int, default=0, help="which of finetune's runs: its label draw and seed")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"cpu: {cpu_model()}, {a.threads} threads, float32")
    data = load_digit_data(a.mnist, False)
    idx = balanced_order(data.train_labels, 1000 * a.run)[: a.labels]
    seed = 1000 * a.run + a.labels
    x, y, xt, yt = data.train_images[idx], data.train_labels[idx], data.test_images[:2000], data.test_labels[:2000]
    if a.pretrained is None:
        what = "scratch"

        def fit(training: Training, checkpoints):
            return train_scratch(x, y, xt, yt, training, seed, checkpoints=checkpoints)
    else:
        base = digit_bcnn()
        base.load_state_dict(load_state(find_weights(a.pretrained, ("bcnn.pt",))))
        f, ft = extract_features(base, x), extract_features(base, xt)
        rms = float(f.square().mean().sqrt()) or 1.0  # one number from the labelled digits, as finetune does
        what = f"head on {a.pretrained}"

        def fit(training: Training, checkpoints):
            return finetune_frozen(f / rms, y, ft / rms, yt, training, seed, checkpoints=checkpoints)

    counts = sorted(int(t) for t in a.iterations.split(","))
    rule = finetune_iterations(get_budget(a.budget, get_protocol("seed")), a.labels)
    # one run to the largest count; the others are read off it (a checkpoint is the shorter run itself under
    # the constant schedule: tests/test_egomotion_budgets.py)
    longest = max(counts + [rule])
    start = time.perf_counter()
    run = fit(Training(longest, 125, 0.01, "sgd", "constant"), checkpoints=counts + [rule])
    errors = {**run.at, longest: run}
    for iterations in counts:
        print(f"{what}  labels {a.labels}  run {a.run}  iterations {iterations}  training error "
              f"{100 * errors[iterations].train:.2f}%", flush=True)
    print(f"one run of {longest} iterations: {time.perf_counter() - start:.0f} s")
    best = min(100 * errors[n].train for n in counts)
    chosen = min(n for n in counts if 100 * errors[n].train <= best + a.within)
    print(f"chosen on training error: {chosen} iterations (the smallest within {a.within} points of {best:.2f}%)")
    for label, n in (("chosen", chosen), ("rule's", rule)):
        print(f"test error at the {label} {n} iterations: {100 * errors[n].test:.2f}% "
              f"(training {100 * errors[n].train:.2f}%)")


if __name__ == "__main__":
    main()
