"""Classification metrics on probability arrays (pure NumPy, so the env and evaluation share them).

The central quantity is the paper's confidence difference (Sec. III, reward):
``C_diff(O_target) = C(O_target) - max_{O != O_target} C(O)``, in [-1, 1]. It is positive exactly
when the target class wins, and grows with the margin, which is why the paper uses it as reward.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def confidence_difference(probs: np.ndarray, target: int | np.ndarray) -> np.ndarray | float:
    """Confidence of ``target`` minus the largest confidence of any other class.

    Args:
        probs: class probabilities, (C,) for one view or (N, C) for a batch; C >= 2.
        target: the true class, an int (broadcast over the batch) or (N,) ints.

    Returns:
        A float for (C,) input, else an (N,) float array. A tie for first place gives 0; a target
        that is not the arg-max gives a negative value.
    """
    p = np.asarray(probs, dtype=np.float64)
    if (
        p.ndim == 1
        and len(p) >= 2
        and isinstance(target, int | np.integer)
        and 0 <= target < len(p)
    ):
        # one view (the env's step): the same number as the batch path below, without copies
        k = int(target)
        others = np.maximum(p[:k].max(initial=-np.inf), p[k + 1 :].max(initial=-np.inf))
        return float(p[k] - others)
    single = p.ndim == 1
    if single:
        p = p[None, :]
    if p.ndim != 2:
        raise ValueError(f"probs must be (C,) or (N, C) (got shape {np.shape(probs)})")
    n, c = p.shape
    if c < 2:
        raise ValueError(f"the confidence difference needs at least 2 classes (got {c})")
    t = np.broadcast_to(np.asarray(target, dtype=np.int64), (n,))
    if np.any((t < 0) | (t >= c)):
        raise ValueError(f"target must be in [0, {c}) (got {target!r})")
    rows = np.arange(n)
    own = p[rows, t]
    others = p.copy()
    others[rows, t] = -np.inf
    diff = own - others.max(axis=1)
    return float(diff[0]) if single else diff


def accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Fraction of predictions equal to the labels (NaN for an empty set)."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"shapes differ: {y_true.shape} vs {y_pred.shape}")
    return float(np.mean(y_true == y_pred)) if y_true.size else float("nan")


def per_class_accuracy(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> np.ndarray:
    """Recall of each class (n_classes,), NaN for a class with no samples."""
    y_true, y_pred = np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)
    total = np.bincount(y_true, minlength=n_classes).astype(np.float64)
    right = np.bincount(y_true[y_true == y_pred], minlength=n_classes).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, right / np.maximum(total, 1), np.nan)


def confusion_matrix(
    y_true: np.ndarray, y_pred: np.ndarray, n: int, normalise: str | None = "true"
) -> np.ndarray:
    """(n, n) matrix, rows = true class, columns = predicted class.

    ``normalise="true"`` divides each row by its count (rows of absent classes stay 0), as in the
    paper's confusion-matrix figure; ``"pred"`` divides columns, ``"all"`` the total, ``None``
    keeps counts.
    """
    y_true, y_pred = np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)
    counts = np.zeros((n, n), dtype=np.float64)
    np.add.at(counts, (y_true, y_pred), 1.0)
    if normalise is None:
        return counts
    if normalise == "true":
        denom = counts.sum(axis=1, keepdims=True)
    elif normalise == "pred":
        denom = counts.sum(axis=0, keepdims=True)
    elif normalise == "all":
        denom = np.array(counts.sum())
    else:
        raise ValueError(f"normalise must be 'true', 'pred', 'all' or None (got {normalise!r})")
    return np.divide(counts, denom, out=np.zeros_like(counts), where=denom > 0)


def fuse_probabilities(probs_per_view: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """Fuse views by multiplying their class probabilities and renormalising (naive Bayes).

    Treats the views as independent evidence under a uniform prior. Computed as a sum of logs and
    a log-sum-exp, so ten confident views do not underflow; an exact 0 is floored at the smallest
    positive float64, so one zero vetoes a class without turning the result into NaN.

    Args:
        probs_per_view: V arrays of the same shape (..., C), or one array (V, ..., C).

    Returns:
        float64 array (..., C) summing to 1 along the last axis.
    """
    p = np.asarray(probs_per_view, dtype=np.float64)
    if p.ndim < 2 or p.shape[0] == 0:
        raise ValueError(f"expected at least one view of shape (..., C) (got shape {p.shape})")
    log_p = np.log(np.maximum(p, np.finfo(np.float64).tiny)).sum(axis=0)
    log_p -= log_p.max(axis=-1, keepdims=True)
    fused = np.exp(log_p)
    return fused / fused.sum(axis=-1, keepdims=True)
