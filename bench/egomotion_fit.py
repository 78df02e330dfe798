"""How many finetuning iterations BCNN-F500-D-Op trained from scratch needs to fit its labelled digits.

The measurement behind ``features.egomotion.budgets.finetune_iterations``. The
scratch network is trained by ``evaluate.train_scratch``, as ``p2v egomotion
finetune`` trains it under the seed's protocol (SGD, momentum 0.9, weight decay
5e-4, a constant 0.01, batch 125), once per iteration count in ``--iterations``.
Its initialisation and batches are seeded alike for every count, so a longer run
continues a shorter one. Each count prints its error on its own labelled digits
(training error), on the first 2,000 test digits, and its seconds:

    python bench/egomotion_fit.py --mnist ../shared/data/mnist --labels 1000 --iterations 100,200,300

One labelled set per call (the first ``--labels`` of ``evaluate.balanced_order``,
seed 0), float32; the CPU is printed first.
"""
from __future__ import annotations

import argparse
import time

import torch

from encoding.hardware import cpu_model
from features.egomotion.evaluate import Training, balanced_order, train_scratch
from features.egomotion.mnist import load_digit_data


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mnist", required=True, help="folder of the MNIST IDX files")
    p.add_argument("--labels", type=int, default=1000)
    p.add_argument("--iterations", default="100,200,300", help="comma-separated iteration counts")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"cpu: {cpu_model()}, {a.threads} threads, float32")
    data = load_digit_data(a.mnist, False)
    idx = balanced_order(data.train_labels, 0)[: a.labels]
    for iterations in sorted(int(t) for t in a.iterations.split(",")):
        start = time.perf_counter()
        err = train_scratch(data.train_images[idx], data.train_labels[idx], data.test_images[:2000],
                            data.test_labels[:2000], Training(iterations, 125, 0.01, "sgd", "constant"), a.labels)
        print(f"labels {a.labels}  iterations {iterations}  training error {100 * err.train:.2f}%  "
              f"test error {100 * err.test:.2f}%  {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
