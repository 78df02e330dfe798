"""How many finetuning iterations BCNN-F500-D-Op trained from scratch needs to fit its labelled digits.

The measurement behind ``features.egomotion.budgets.finetune_iterations``: the
scratch network is trained as ``p2v egomotion finetune`` trains it under the
seed's protocol (SGD, momentum 0.9, weight decay 5e-4, a constant 0.01, batch
125, batches drawn with replacement), and every ``--every`` iterations its
error on its own labelled digits (training error) and on the first 2,000 test
digits is printed, with the seconds so far (evaluation included):

    python bench/egomotion_fit.py --mnist ../shared/data/mnist --labels 1000 --iterations 400 --every 50

One run per call (the labelled digits are the first ``--labels`` of
``evaluate.balanced_order``, seed 0), float32; the CPU is printed first.
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch
import torch.nn.functional as F

from features.egomotion.evaluate import N_CLASSES, _error, balanced_order
from features.egomotion.mnist import load_digit_data
from features.egomotion.networks import DIGIT_SIZE, digit_bcnn, finetune_classifier, normalize_digits
from features.egomotion.train import make_optimizer, seeded


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mnist", required=True, help="folder of the MNIST IDX files")
    p.add_argument("--labels", type=int, default=1000)
    p.add_argument("--iterations", type=int, default=400)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"cpu: {platform.processor() or platform.machine()}, {a.threads} threads, float32")
    data = load_digit_data(a.mnist, False)
    idx = balanced_order(data.train_labels, 0)[: a.labels]
    x = normalize_digits(torch.from_numpy(np.ascontiguousarray(data.train_images[idx])))
    y = torch.as_tensor(data.train_labels[idx], dtype=torch.long)
    xt = normalize_digits(torch.from_numpy(np.ascontiguousarray(data.test_images[:2000])))
    yt = torch.as_tensor(data.test_labels[:2000], dtype=torch.long)
    generator = torch.Generator().manual_seed(a.labels)
    with seeded(a.labels, "cpu"):
        model = finetune_classifier(digit_bcnn(), (1, DIGIT_SIZE, DIGIT_SIZE), N_CLASSES)
    optimizer = make_optimizer(list(model.parameters()), 0.01, "sgd")
    start = time.perf_counter()
    for it in range(1, a.iterations + 1):
        model.train()
        batch = torch.randint(0, a.labels, (min(125, a.labels),), generator=generator)
        loss = F.cross_entropy(model(x[batch]), y[batch])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if it % a.every == 0:
            model.eval()
            train = _error(lambda i, j: model(x[i:j]), a.labels, y)
            test = _error(lambda i, j: model(xt[i:j]), len(yt), yt)
            print(f"labels {a.labels}  iteration {it}  training error {100 * train:.2f}%  "
                  f"test error {100 * test:.2f}%  {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
