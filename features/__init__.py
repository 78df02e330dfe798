"""Images -> feature spaces, with no fMRI knowledge: ConvNet layers (torchvision, CaffeNet), the Gabor-wavelet
pyramid, the 19 categories, the embedded stimuli and photos, weights, feature stores streamed to disk, image
collections for voxel tuning; :mod:`features.egomotion` is the "Learning to See by Moving" half.
"""
from __future__ import annotations

from encoding.base.lazy import lazy_exports

#: Public name -> the module of this package that defines it, imported on first use
#: (:func:`encoding.base.lazy.lazy_exports`); tests/test_layers.py counts these as imports.
_LAZY = {
    "CaffeNet": "caffenet",
    "category_features": "categories",
    "CategoryFeatures": "categories",
    "extract_arrays": "extract",
    "extract_images": "extract",
    "extract_study": "extract",
    "FeatureStore": "store",
    "GaborPyramid": "gabor",
    "GaborPyramidParams": "gabor",
    "generate_stimuli": "stimuli",
    "imagenet_file": "weights",
    "LayeredConvNet": "convnet",
    "load_convnet": "convnet",
    "load_library": "photos",
    "load_weights": "weights",
    "open_collection": "collections",
    "open_store": "store",
    "Preprocessing": "convnet",
    "StimulusSet": "stimuli",
    "study_stimuli": "stimuli",
}

__all__ = [
    "CaffeNet",
    "category_features",
    "CategoryFeatures",
    "extract_arrays",
    "extract_images",
    "extract_study",
    "FeatureStore",
    "GaborPyramid",
    "GaborPyramidParams",
    "generate_stimuli",
    "imagenet_file",
    "LayeredConvNet",
    "load_convnet",
    "load_library",
    "load_weights",
    "open_collection",
    "open_store",
    "Preprocessing",
    "StimulusSet",
    "study_stimuli",
]

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
