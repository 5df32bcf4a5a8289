"""The object classifier: BasicNet, its training recipe, metrics and the shared batched predictor.

Never imports gymnasium or pybullet, so training and evaluation tools can use it on their own.
The names below are imported when first used (PEP 562), so that ``nbv.classifier.metrics``
(numpy only: C_diff, fusion, accuracy) is importable without torch or the config.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nbv.classifier.basicnet import (
        IMAGENET_MEAN,
        IMAGENET_STD,
        BasicNet,
        count_layers,
        preprocess,
    )
    from nbv.classifier.checkpoint import load_checkpoint
    from nbv.classifier.metrics import (
        accuracy,
        confidence_difference,
        confusion_matrix,
        fuse_probabilities,
        per_class_accuracy,
    )
    from nbv.classifier.predict import (
        Predictor,
        agreement,
        bf16_is_fast,
        cpu_has_fast_bf16,
        fold_batchnorm,
        resolve_device,
    )
    from nbv.classifier.train import TrainResult, augment_batch, train_classifier

#: name -> the module of this package that owns it
_OWNERS = {
    **dict.fromkeys(
        ("IMAGENET_MEAN", "IMAGENET_STD", "BasicNet", "count_layers", "preprocess"), "basicnet"
    ),
    "load_checkpoint": "checkpoint",
    **dict.fromkeys(
        (
            "accuracy",
            "confidence_difference",
            "confusion_matrix",
            "fuse_probabilities",
            "per_class_accuracy",
        ),
        "metrics",
    ),
    **dict.fromkeys(
        (
            "Predictor",
            "agreement",
            "bf16_is_fast",
            "cpu_has_fast_bf16",
            "fold_batchnorm",
            "resolve_device",
        ),
        "predict",
    ),
    **dict.fromkeys(("TrainResult", "augment_batch", "train_classifier"), "train"),
}

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "BasicNet",
    "Predictor",
    "TrainResult",
    "accuracy",
    "agreement",
    "augment_batch",
    "bf16_is_fast",
    "confidence_difference",
    "confusion_matrix",
    "count_layers",
    "cpu_has_fast_bf16",
    "fold_batchnorm",
    "fuse_probabilities",
    "load_checkpoint",
    "per_class_accuracy",
    "preprocess",
    "resolve_device",
    "train_classifier",
]


def __getattr__(name: str) -> Any:
    if name not in _OWNERS:
        raise AttributeError(f"module 'nbv.classifier' has no attribute {name!r}")
    return getattr(importlib.import_module(f"nbv.classifier.{_OWNERS[name]}"), name)
