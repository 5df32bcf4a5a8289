"""The object classifier: BasicNet, its training recipe, metrics and the shared batched predictor.

Never imports gymnasium or pybullet, so training and evaluation tools can use it on their own.
"""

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
