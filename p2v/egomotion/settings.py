"""What ``p2v egomotion finetune`` is asked to do: its options as one :class:`FinetuneSettings`.

:mod:`p2v.egomotion.cli` builds it from the command line; the digit run (:mod:`.digits`) and the natural-image
probes (:mod:`.natural`) read the fields they use, so neither sees the argparse namespace.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class FinetuneSettings:
    """The options of ``p2v egomotion finetune`` (defaults as on the command line).

    Attributes
    ----------
    pretrained : Path
        Output folder of ``pretrain`` (or one method's subfolder, or a snapshot).
    out : Path
        Output folder.
    labels : list of int
        Digits: label budgets.
    per_category : list of int
        Natural: labelled images per category.
    runs : int
        Runs per method and label budget.
    scratch : bool
        Digits: also train from scratch.
    n_images : int or None
        Natural: evaluation stimuli (None: 600).
    test_limit : int or None
        Digits: test on the first ``test_limit`` test digits only (None: all).
    budget, protocol : str
        Names of the budget and the protocol (:mod:`features.egomotion.budgets`).
    iterations, batch_size : int or None
        Digits: override the budget's finetuning iterations (exactly this many at every label budget) and batch.
    lr : float or None
        Digits: override the budget's finetuning learning rate.
    until_fit : bool
        Digits: the stopping rule (issue 39): from each label budget's count, double the iterations while the
        training error falls by >= 0.1 points and is not 0, at most ``budgets.FIT_DOUBLINGS`` times.
    mnist : Path or None
        Digits: folder of the MNIST IDX files (None: scikit-learn's digits).
    download : bool
        Digits: let torchvision download MNIST into ``mnist``.
    seed : int
        Seed of every draw.
    device : str
        Torch device.
    fast : bool or None
        The device's fast path (None: where native; False: plain float32).
    compute_dtype : str or None
        Force the compute dtype.
    quiet : bool
        No progress bars.
    force : bool
        Overwrite a finished ``out``.
    """

    pretrained: Path
    out: Path
    labels: list[int] = field(default_factory=lambda: [100, 300, 1000, 10000])
    per_category: list[int] = field(default_factory=lambda: [5, 20])
    runs: int = 3
    scratch: bool = True
    n_images: int | None = None
    test_limit: int | None = None
    budget: str = "quick"
    protocol: str = "tuned"
    iterations: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    until_fit: bool = False
    mnist: Path | None = None
    download: bool = False
    seed: int = 0
    device: str = "cpu"
    fast: bool | None = None
    compute_dtype: str | None = None
    quiet: bool = False
    force: bool = False
