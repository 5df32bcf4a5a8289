"""Evaluation metrics, pure numpy, computed from the per-step table (``steps.csv``).

Two kinds of decisions are kept apart (ARCHITECTURE: "two ways to observe"):
- label-chosen ("oracle"): the paper's best pose = the view with the largest C_diff, which needs
  the true label. It is shown, and named, as an oracle.
- label-free: the view the classifier itself is most confident about, and the class probabilities
  fused over the views so far (product rule). A deployed system can make these decisions.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from nbv.classifier.metrics import confusion_matrix


class Episodes(NamedTuple):
    """Per-episode arrays (E episodes, T+1 steps; step 0 = the start pose)."""

    object: np.ndarray  # (E,)
    true: np.ndarray  # (E,)
    c_diff: np.ndarray  # (E, T+1)
    conf_true: np.ndarray  # (E, T+1)
    max_prob: np.ndarray  # (E, T+1)
    pred: np.ndarray  # (E, T+1)
    probs: np.ndarray  # (E, T+1, C)


def to_episodes(table: dict[str, np.ndarray]) -> Episodes:
    """Group the step rows of ONE policy into episodes (padded with the last step if an episode
    ended early)."""
    keys = np.stack([table["object"], table["episode"]], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    steps = np.asarray(table["step"], dtype=np.int64)
    T = int(steps.max()) + 1
    n_cls = sum(1 for k in table if k.startswith("p") and k[1:].isdigit())
    E = len(uniq)
    out = {k: np.full((E, T), np.nan) for k in ("c_diff", "conf_true", "max_prob", "pred")}
    probs = np.full((E, T, n_cls), np.nan)
    for k in out:
        out[k][inverse, steps] = table["predicted_class" if k == "pred" else k]
    probs[inverse, steps] = np.stack([table[f"p{c}"] for c in range(n_cls)], axis=1)
    for t in range(1, T):  # pad early-terminated episodes with their last step
        miss = np.isnan(out["c_diff"][:, t])
        for k in out:
            out[k][miss, t] = out[k][miss, t - 1]
        probs[miss, t] = probs[miss, t - 1]
    true = np.zeros(E, dtype=np.int64)
    true[inverse] = table["true_class"]
    return Episodes(
        uniq[:, 0].astype(np.int64),
        true,
        out["c_diff"],
        out["conf_true"],
        out["max_prob"],
        out["pred"].astype(np.int64),
        probs,
    )


def paper_table(ep: Episodes, metric: str) -> dict[str, Any]:
    """The paper's evaluation table for ``metric`` (``c_diff`` or ``conf_true``): per object the
    start value, first chosen pose (value, change), best pose (value, change; chosen with the
    label), steps to the best pose; and the average over objects."""
    values = getattr(ep, metric)
    best_step = np.argmax(
        ep.c_diff, axis=1
    )  # the paper's best pose: largest C_diff (needs the label)
    rows = np.arange(len(values))
    start, first, best = values[:, 0], values[:, 1], values[rows, best_step]
    per_object = {}
    for o in np.unique(ep.object):
        m = ep.object == o
        per_object[int(o)] = {
            "start": float(start[m].mean()),
            "first": float(first[m].mean()),
            "first_change": float((first - start)[m].mean()),
            "best": float(best[m].mean()),
            "best_change": float((best - start)[m].mean()),
            "steps_to_best": float(best_step[m].mean()),
            "episodes": int(m.sum()),
        }
    mean = {
        k: float(np.mean([v[k] for v in per_object.values()]))
        for k in next(iter(per_object.values()))
        if k != "episodes"
    }
    return {"per_object": per_object, "mean": mean}


def decide(ep: Episodes, k: int, rule: str) -> np.ndarray:
    """The class decided after views 0..k by ``rule``: ``most_confident`` (label-free), ``fused``
    (label-free, product of probabilities), ``oracle_best`` (the largest C_diff: needs the label)."""
    rows = np.arange(len(ep.true))
    if rule == "most_confident":
        return ep.pred[rows, np.argmax(ep.max_prob[:, : k + 1], axis=1)]
    if rule == "oracle_best":
        return ep.pred[rows, np.argmax(ep.c_diff[:, : k + 1], axis=1)]
    if rule == "fused":
        logp = np.log(np.clip(ep.probs[:, : k + 1], 1e-12, 1.0)).sum(axis=1)
        return np.argmax(logp, axis=1)
    raise ValueError(f"unknown decision rule {rule!r}")


DECISION_RULES = ("most_confident", "fused", "oracle_best")


def accuracy_vs_views(ep: Episodes) -> dict[str, list[float]]:
    T = ep.c_diff.shape[1]
    return {
        rule: [float(np.mean(decide(ep, k, rule) == ep.true)) for k in range(T)]
        for rule in DECISION_RULES
    }


def bootstrap_ci(
    correct: np.ndarray, resamples: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of a mean over episodes (one seed: the spread over start
    poses, not over training runs)."""
    correct = np.asarray(correct, dtype=np.float64)
    if len(correct) == 0:
        return (float("nan"), float("nan"))
    idx = np.random.default_rng(seed).integers(0, len(correct), (resamples, len(correct)))
    means = correct[idx].mean(axis=1)
    a = (1.0 - level) / 2.0
    return float(np.quantile(means, a)), float(np.quantile(means, 1.0 - a))


def accuracy_ci_vs_views(ep: Episodes) -> dict[str, list[list[float]]]:
    T = ep.c_diff.shape[1]
    return {
        rule: [list(bootstrap_ci(decide(ep, k, rule) == ep.true)) for k in range(T)]
        for rule in DECISION_RULES
    }


def evaluate_episodes(ep: Episodes, n_classes: int) -> dict[str, Any]:
    """Everything metrics.json holds for one policy."""
    T = ep.c_diff.shape[1] - 1
    best_pred = decide(ep, T, "oracle_best")
    return {
        "episodes": int(len(ep.true)),
        "steps": T,
        "c_diff": paper_table(ep, "c_diff"),
        "conf_true": paper_table(ep, "conf_true"),
        "accuracy_start_view": float(np.mean(ep.pred[:, 0] == ep.true)),
        "accuracy_best_pose_oracle": float(np.mean(best_pred == ep.true)),
        "accuracy_vs_views": accuracy_vs_views(ep),
        "accuracy_vs_views_ci95": accuracy_ci_vs_views(ep),
        "confusion_best_pose_oracle": confusion_matrix(ep.true, best_pred, n_classes).tolist(),
    }
