"""The fixed tour: the best fixed sequence of view changes relative to the start pose, chosen on
the validation starts with the run's own classifier, then applied unchanged and label-free
(:class:`nbv.policies.baselines.FixedTour`; the idea of MVSelect, CVPR 2024, for T views).

The library is ``n`` rotations drawn uniformly (a named seed stream), each turning the start
pose's orientation in the world frame about the object's origin (the position stays). Each turn
is looked at once from each validation start (the step's own move, from the start pose's joints;
no new view where the arm cannot reach it or the object leaves the image). The tour is then
chosen greedily, action by action: the turn whose view, fused with the views chosen before it,
gives the largest mean C_diff of the fused probabilities over the validation starts (a turn
within ``env.new_view_min_rotation_deg`` of one chosen before adds nothing: at test it would
bring no new view) (the label
is used here, on validation data only, as a classifier's training does). For each action the
whole ranking is kept, so that at test an unreachable turn is replaced by the next-ranked one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nbv.classifier.metrics import confidence_difference, fuse_probabilities
from nbv.geometry import quat_angle_deg, random_quat_uniform
from nbv.io import atomic_write_json, read_json
from nbv.policies.baselines import turned
from nbv.policies.registry import EvalContext
from nbv.seeding import make_rng


def tour_library(seed: int, n: int) -> np.ndarray:
    """``n`` rotations (quaternions x, y, z, w) drawn uniformly, the same for a given seed."""
    return random_quat_uniform(make_rng(seed, "fixed_tour"), n)


def look_at_library(
    env: Any, starts: dict[str, np.ndarray], library: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(probabilities (S, 1 + L, C): the start view, then each turn of the library looked at
    from that start, NaN where the turn brings no new view; true classes (S,))."""
    views = np.full((len(starts["object"]), 1 + len(library), env.n_classes), np.nan)
    for s, (obj, pose) in enumerate(zip(starts["object"], starts["pose"], strict=True)):
        _, info = env.reset(options={"object": int(obj), "pose": pose})
        views[s, 0] = info["probabilities"]
        start = env.achieved_pose
        for r, rotation in enumerate(library):
            seen = env.look_ahead(env.box.from_pose(turned(start, rotation)))
            if seen.probabilities is not None and seen.new_view:
                views[s, 1 + r] = seen.probabilities
    return views, np.asarray(starts["object"], dtype=np.int64)


def _fused_cdiff(fused: np.ndarray, true: np.ndarray) -> float:
    values = [float(confidence_difference(f, int(t))) for f, t in zip(fused, true, strict=True)]
    return float(np.mean(values))


def _fuse_where_seen(fused: np.ndarray, view: np.ndarray) -> np.ndarray:
    """``fused`` (S, C) with ``view`` (S, C; NaN rows: no new view) fused in where it was seen."""
    seen = ~np.isnan(view[:, 0])
    out = fused.copy()
    if seen.any():
        out[seen] = fuse_probabilities([fused[seen], view[seen]])
    return out


def too_close(library: np.ndarray, min_deg: float) -> np.ndarray:
    """(L, L) bool: turns a and b give the same view (of any start) when they are less than
    ``min_deg`` apart: the start turned by a and by b differ by the angle between a and b."""
    lib = np.asarray(library, dtype=np.float64)
    angles = np.array([[float(quat_angle_deg(a, b)) for b in lib] for a in lib])
    return angles < min_deg


def choose_tour(
    views: np.ndarray, true: np.ndarray, steps: int, close: np.ndarray | None = None
) -> tuple[list[list[int]], list[float]]:
    """The greedy choice over the looked-at views (S, 1 + L, C; index 0 the start view, NaN: no
    new view there): for each of ``steps`` actions, the library's turns (0-based) ranked by the
    mean fused C_diff over the starts that they give after the turns chosen before them, best
    first (a turn chosen once is not ranked again; once all are chosen the last ranking
    repeats), and the mean fused C_diff after each chosen turn. ``close`` (L, L, from
    :func:`too_close`): a turn too close to one chosen before brings no new view (it would not
    be fused at test), so it adds nothing here either."""
    n_turns = views.shape[1] - 1
    fused = views[:, 0].copy()
    chosen: list[int] = []
    ranking: list[list[int]] = []
    levels: list[float] = []
    nothing = np.full_like(views[:, 0], np.nan)

    def view(r: int) -> np.ndarray:
        if close is not None and any(close[r, c] for c in chosen):
            return nothing
        return views[:, 1 + r]

    for _ in range(steps):
        left = [r for r in range(n_turns) if r not in chosen]
        if not left:
            ranking.append(list(ranking[-1]))
            levels.append(levels[-1])
            continue
        scores = [_fused_cdiff(_fuse_where_seen(fused, view(r)), true) for r in left]
        order = [left[i] for i in np.argsort(-np.asarray(scores), kind="stable")]
        fused = _fuse_where_seen(fused, view(order[0]))
        chosen.append(order[0])
        ranking.append(order)
        levels.append(max(scores))
    return ranking, levels


def make_tour(
    env: Any, starts: dict[str, np.ndarray], steps: int, n_turns: int, seed: int
) -> dict[str, Any]:
    """The tour as JSON: its library of turns, the ranking for each action, the chosen turns
    and the validation mean fused C_diff after each."""
    library = tour_library(seed, n_turns)
    views, true = look_at_library(env, starts, library)
    ranking, levels = choose_tour(
        views, true, steps, too_close(library, env.new_view_thresholds()[0])
    )
    return {
        "library": library.tolist(),
        "ranking": ranking,
        "tour": [r[0] for r in ranking],
        "validation_fused_cdiff": levels,
        "validation_start_fused_cdiff": _fused_cdiff(views[:, 0], true),
        "validation_starts": int(len(true)),
    }


#: the selection rule: 2 = a turn within the new-view angle of one chosen before adds nothing
#: (tours of 1 were chosen without that)
TOUR_RULE = 2


def tour_inputs(ctx: EvalContext) -> dict[str, Any]:
    """What an evaluation's tour is chosen from: it is chosen again (and evaluated again) when
    any changes."""
    e = ctx.cfg.eval
    return {
        "classifier_sha256": ctx.classifier_sha256,
        "protocol": ctx.protocol,
        "rule": TOUR_RULE,
        "steps": e.steps,
        "tour_candidates": e.tour_candidates,
        "seed": ctx.cfg.seed,
        "new_view_min_rotation_deg": ctx.env.new_view_thresholds()[0],
    }


def evaluation_tour(ctx: EvalContext) -> dict[str, Any]:
    """The fixed tour of an evaluation (``eval/<agent>/fixed_tour/tour.json``): chosen on the
    mode's validation starts (the agents' own, never the evaluation's) with the env's
    classifier; remade when what it is chosen from changed (:func:`tour_inputs`)."""
    path = ctx.folder / "fixed_tour" / "tour.json"
    inputs = tour_inputs(ctx)
    if path.exists():
        stored = read_json(path, "fixed tour")
        if isinstance(stored, dict) and stored.get("inputs") == inputs:
            return stored
    starts = ctx.validation_starts()
    ctx.log(
        f"[eval {ctx.agent}/fixed_tour] choosing the tour on {len(starts['object'])} "
        "validation starts"
    )
    e = ctx.cfg.eval
    tour = make_tour(ctx.env, starts, e.steps, e.tour_candidates, ctx.cfg.seed)
    tour["inputs"] = inputs
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, tour)
    return tour
