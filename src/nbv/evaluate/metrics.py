"""Evaluation metrics, pure numpy, computed from the per-step table (``steps.csv``).

Two kinds of decisions are kept apart (ARCHITECTURE: "two ways to observe"):
- label-chosen ("oracle"): the paper's best pose = the view after the action (1..T) with the
  largest C_diff, which needs the true label. It is shown, and named, as an oracle.
- label-free: the new view the classifier itself is most confident about, and the class
  probabilities fused over the new views so far (product rule). A deployed system can make these
  decisions. A new view is the start view or a step's view where the arm reached the pose, the
  object is fully in view and the pose is far enough from every view fused before
  (``env.new_view_min_rotation_deg`` / ``_position_m``; steps.csv's ``new_view``); a refused
  step repeats the old view and is not counted again.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from nbv.classifier.metrics import confusion_matrix


class Episodes(NamedTuple):
    """Per-episode arrays (E episodes, T+1 steps; step 0 = the start pose, step t = after action t)."""

    object: np.ndarray  # (E,)
    true: np.ndarray  # (E,)
    cdiff: np.ndarray  # (E, T+1)
    conf_true: np.ndarray  # (E, T+1)
    max_prob: np.ndarray  # (E, T+1)
    pred: np.ndarray  # (E, T+1)
    probs: np.ndarray  # (E, T+1, C)
    new_view: np.ndarray  # (E, T+1) bool: a new view was fused at this step (step 0 always)
    reachable: np.ndarray  # (E, T+1) bool: False = the action was refused (the view is the old one)
    in_view: np.ndarray  # (E, T+1) bool
    renders: np.ndarray  # (E,) renders in the episode (look-ahead included)
    classifier_calls: np.ndarray  # (E,) images classified in the episode (look-ahead included)
    present: np.ndarray  # (E, T+1) bool: False for the padding of an episode that ended early
    ik_checks: np.ndarray | None = None  # (E,) IK solves outside the steps (None: not recorded)
    no_candidate: np.ndarray | None = None  # (E, T+1) bool: the policy stayed, all refused


_STEP_COLUMNS = ("cdiff", "conf_true", "max_prob", "pred", "new_view", "reachable", "in_view")


def to_episodes(table: dict[str, np.ndarray]) -> Episodes:
    """Group the step rows of ONE policy into episodes (an episode that ended early is padded
    with its last view: no new view, nothing refused)."""
    keys = np.stack([table["object"], table["episode"]], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    steps = np.asarray(table["step"], dtype=np.int64)
    T = int(steps.max()) + 1
    n_cls = sum(1 for k in table if k.startswith("p") and k[1:].isdigit())
    E = len(uniq)
    source = {"pred": "predicted_class"}
    out = {k: np.full((E, T), np.nan) for k in _STEP_COLUMNS}
    present = np.zeros((E, T), dtype=bool)
    present[inverse, steps] = True
    for k in out:
        out[k][inverse, steps] = np.asarray(table[source.get(k, k)], dtype=np.float64)
    probs = np.full((E, T, n_cls), np.nan)
    probs[inverse, steps] = np.stack([table[f"p{c}"] for c in range(n_cls)], axis=1)
    for t in range(1, T):  # pad early-terminated episodes with their last view
        miss = ~present[:, t]
        for k in out:
            out[k][miss, t] = out[k][miss, t - 1]
        out["new_view"][miss, t] = 0.0
        out["reachable"][miss, t] = 1.0
        probs[miss, t] = probs[miss, t - 1]
    true = np.zeros(E, dtype=np.int64)
    true[inverse] = table["true_class"]
    counters = {}
    for k in ("renders", "classifier_calls", "ik_checks"):
        if k not in table:  # steps.csv written before the column existed
            continue
        counters[k] = np.zeros(E, dtype=np.int64)
        np.maximum.at(counters[k], inverse, np.asarray(table[k], dtype=np.int64))
    no_candidate = None
    if "no_candidate" in table:
        no_candidate = np.zeros((E, T), dtype=bool)
        no_candidate[inverse, steps] = np.asarray(table["no_candidate"], dtype=bool)
    return Episodes(
        uniq[:, 0].astype(np.int64),
        true,
        out["cdiff"],
        out["conf_true"],
        out["max_prob"],
        out["pred"].astype(np.int64),
        probs,
        out["new_view"].astype(bool),
        out["reachable"].astype(bool),
        out["in_view"].astype(bool),
        counters["renders"],
        counters["classifier_calls"],
        present,
        counters.get("ik_checks"),
        no_candidate,
    )


def best_step(ep: Episodes, k: int | None = None) -> np.ndarray:
    """The paper's best pose, chosen with the label: per episode the action t in 1..k (default
    all) after which C_diff was largest (the first such on ties). The start pose is not a
    candidate, so the best change can be negative. As in the paper, every view after an action
    is a candidate, a view cut by the image border too; a refused action leaves the previous
    view, which is then the view after that action."""
    k = ep.cdiff.shape[1] - 1 if k is None else k
    if k < 1:
        raise ValueError("the best pose needs at least one action")
    return 1 + np.argmax(ep.cdiff[:, 1 : k + 1], axis=1)


def paper_table(ep: Episodes, metric: str) -> dict[str, Any]:
    """The paper's evaluation table for ``metric`` (``cdiff`` or ``conf_true``): per object the
    start value, first chosen pose (value, change), best pose (value, change; chosen with the
    label among actions 1..T), steps to the best pose (the mean of the per-episode integer step
    1..T); and the mean over objects of each column (the paper: 4.28 steps = 77 / 18)."""
    values = getattr(ep, metric)
    best = best_step(ep)
    rows = np.arange(len(values))
    start, first, best_value = values[:, 0], values[:, 1], values[rows, best]
    per_object = {}
    for o in np.unique(ep.object):
        m = ep.object == o
        per_object[int(o)] = {
            "start": float(start[m].mean()),
            "first": float(first[m].mean()),
            "first_change": float((first - start)[m].mean()),
            "best": float(best_value[m].mean()),
            "best_change": float((best_value - start)[m].mean()),
            "steps_to_best": float(best[m].mean()),
            "episodes": int(m.sum()),
        }
    mean = {
        k: float(np.mean([v[k] for v in per_object.values()]))
        for k in next(iter(per_object.values()))
        if k != "episodes"
    }
    return {"per_object": per_object, "mean": mean}


def decide(ep: Episodes, k: int, rule: str) -> np.ndarray:
    """The class decided after actions 1..k (k = 0: the start view alone) by ``rule``:

    - ``most_confident`` (label-free): the prediction of the new view with the largest max
      probability;
    - ``fused`` (label-free): the arg-max of the product of the new views' probabilities;
    - ``oracle_best`` (needs the label): the prediction at :func:`best_step` over actions 1..k.

    Only new views count (the start view, and reached, in-view steps): a refused action repeats
    the old view and is not counted again.
    """
    rows = np.arange(len(ep.true))
    new = ep.new_view[:, : k + 1]
    if rule == "most_confident":
        score = np.where(new, ep.max_prob[:, : k + 1], -np.inf)
        return ep.pred[rows, np.argmax(score, axis=1)]
    if rule == "oracle_best":
        return ep.pred[:, 0] if k == 0 else ep.pred[rows, best_step(ep, k)]
    if rule == "fused":
        logp = np.log(np.clip(ep.probs[:, : k + 1], 1e-12, 1.0))
        return np.argmax(np.where(new[..., None], logp, 0.0).sum(axis=1), axis=1)
    raise ValueError(f"unknown decision rule {rule!r}")


DECISION_RULES = ("most_confident", "fused", "oracle_best")


def accuracy_vs_actions(ep: Episodes) -> dict[str, list[float]]:
    """Accuracy of each decision rule after k = 0..T actions."""
    T = ep.cdiff.shape[1]
    return {
        rule: [float(np.mean(decide(ep, k, rule) == ep.true)) for k in range(T)]
        for rule in DECISION_RULES
    }


def bootstrap_ci(
    correct: np.ndarray, resamples: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of a mean over episodes (one seed: the spread over start
    poses, not over training runs): ``scipy.stats.bootstrap`` (its resamples are those of the
    hand-written version before it, drawn from the same seed: the intervals agree to 1e-14,
    tests/test_metrics.py). One episode has no spread: its interval is its value."""
    from scipy import stats

    correct = np.asarray(correct, dtype=np.float64)
    if len(correct) < 2:
        value = float(correct[0]) if len(correct) else float("nan")
        return (value, value)
    ci = stats.bootstrap(
        (correct,),
        np.mean,
        n_resamples=resamples,
        confidence_level=level,
        method="percentile",
        rng=np.random.default_rng(seed),
        vectorized=True,
    ).confidence_interval
    return float(ci.low), float(ci.high)


def accuracy_ci_vs_actions(ep: Episodes) -> dict[str, list[list[float]]]:
    T = ep.cdiff.shape[1]
    return {
        rule: [list(bootstrap_ci(decide(ep, k, rule) == ep.true)) for k in range(T)]
        for rule in DECISION_RULES
    }


def evaluate_episodes(ep: Episodes, n_classes: int) -> dict[str, Any]:
    """Everything metrics.json holds for one policy."""
    T = ep.cdiff.shape[1] - 1
    best_pred = decide(ep, T, "oracle_best")
    taken = ep.present[:, 1:]  # actions actually taken (not the padding of an early end)
    reached = ep.reachable[:, 1:]
    return {
        "episodes": int(len(ep.true)),
        "steps": T,
        "new_views_per_episode": float(ep.new_view.sum(axis=1).mean()),
        "refused_actions": float(np.mean(~reached[taken])),
        "out_of_view_actions": float(np.mean((reached & ~ep.in_view[:, 1:])[taken])),
        "renders_per_episode": float(ep.renders.mean()),
        "classifier_calls_per_episode": float(ep.classifier_calls.mean()),
        "ik_checks_per_episode": float(ep.ik_checks.mean()) if ep.ik_checks is not None else 0.0,
        "no_candidate_actions": (
            float(np.mean(ep.no_candidate[:, 1:][taken])) if ep.no_candidate is not None else 0.0
        ),
        "cdiff": paper_table(ep, "cdiff"),
        "conf_true": paper_table(ep, "conf_true"),
        "accuracy_start_view": float(np.mean(ep.pred[:, 0] == ep.true)),
        "accuracy_best_pose_oracle": float(np.mean(best_pred == ep.true)),
        "accuracy_vs_actions": accuracy_vs_actions(ep),
        "accuracy_vs_actions_ci95": accuracy_ci_vs_actions(ep),
        "confusion_best_pose_oracle": confusion_matrix(ep.true, best_pred, n_classes).tolist(),
        # per episode (in the order of the start poses): for paired comparisons between policies
        "episode_object": ep.object.tolist(),
        "correct_fused": (decide(ep, T, "fused") == ep.true).astype(int).tolist(),
        # per action count k = 0..T, per episode: for paired intervals after k actions
        "correct_fused_by_k": [
            (decide(ep, k, "fused") == ep.true).astype(int).tolist() for k in range(T + 1)
        ],
    }


def paired_difference(
    correct_a: np.ndarray, correct_b: np.ndarray, resamples: int = 2000, seed: int = 0
) -> dict[str, Any]:
    """Accuracy of A minus accuracy of B on the same episodes (same start poses, same order):
    the mean difference and its 95 % percentile bootstrap interval, resampling episodes in pairs
    (the pairing removes the spread of the start poses that both policies share)."""
    a, b = np.asarray(correct_a, dtype=np.float64), np.asarray(correct_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired episodes differ in number: {a.shape} vs {b.shape}")
    lo, hi = bootstrap_ci(a - b, resamples=resamples, seed=seed)
    return {"difference": float(np.mean(a - b)), "ci95": [lo, hi]}
