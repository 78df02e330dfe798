"""Learning to see by moving (Agrawal, Carreira & Malik, ICCV 2015), and its slowness baseline.

Siamese networks learn from pairs of images with a known relative motion:

* :mod:`.digits_pairs` (digits: shifts in [-3, 3], rotations in 3-degree bins) and
  :mod:`.natural_pairs` (natural images: simulated pan, forward motion, roll)
  generate the pairs on the fly, seeded;
* :mod:`.notation` parses the seed's network notation (``C96-P-C256-P``);
  :mod:`.networks` builds the base (BCNN) and top (TCNN) networks from it;
* :mod:`.losses` holds the egomotion and contrastive slowness objectives,
  :mod:`.train` the pretraining, :mod:`.budgets` its ``quick``/``paper`` sizes;
* :mod:`.digits_evaluate` (digits, Table 2.1) and :mod:`.natural_evaluate`
  (Tables 2.2 and 2.4 analogues) measure what the features are worth;
  :mod:`.table` lays out the tables, :mod:`.filters` draws conv1 (Fig. 2.3);
* :mod:`.correspondences` (warped photos, the stereo pair: known matches) and
  :mod:`.keypoints` (conv3/conv4 nearest-neighbour matching, its error)
  are the Fig. 2.4 analogue, drawn by :mod:`.keypoints_figure`;
* :mod:`.digits_data` reads MNIST (IDX, torchvision, or scikit-learn's digits as a
  labelled fallback), :mod:`.natural_data` the embedded stimuli (:mod:`features.stimuli`, or scikit-image's photos);
* :mod:`.state_dicts` reads a saved state_dict file (the weights pretraining writes);
* ``p2v egomotion`` (the command and the runs that write its folders) is in
  :mod:`p2v.egomotion`, the application layer above this library.
"""
from __future__ import annotations

from encoding.base.lazy import lazy_exports

#: Public name -> the module of this package that defines it, imported on first use
#: (:func:`encoding.base.lazy.lazy_exports`); tests/test_layers.py counts these as imports.
_LAZY = {
    "contrastive_loss": "losses",
    "digit_bcnn": "networks",
    "digit_siamese": "networks",
    "egomotion_loss": "losses",
    "finetune_frozen": "digits_evaluate",
    "get_budget": "budgets",
    "get_protocol": "budgets",
    "linear_probes": "natural_evaluate",
    "load_digit_data": "digits_data",
    "load_natural_images": "natural_data",
    "natural_siamese": "networks",
    "pretrain_digits": "train",
    "pretrain_natural": "train",
    "sample_camera_pairs": "natural_pairs",
    "sample_digit_pairs": "digits_pairs",
    "train_scratch": "digits_evaluate",
}

__all__ = [
    "contrastive_loss",
    "digit_bcnn",
    "digit_siamese",
    "egomotion_loss",
    "finetune_frozen",
    "get_budget",
    "get_protocol",
    "linear_probes",
    "load_digit_data",
    "load_natural_images",
    "natural_siamese",
    "pretrain_digits",
    "pretrain_natural",
    "sample_camera_pairs",
    "sample_digit_pairs",
    "train_scratch",
]

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
