"""The one episode loop outside SB3: a policy from saved start poses, every step recorded."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np


class Policy(Protocol):
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, Any]: ...


POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def rollout(
    policy: Policy,
    env: Any,
    starts: dict[str, np.ndarray],
    steps: int,
    name: str,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``policy`` from each saved start (object, pose) for ``steps`` actions.

    One row per step, step 0 = the start pose, with the label-free quantities (predicted class,
    max probability, all probabilities), the label-based ones (true-class confidence, C_diff),
    whether the step brought a new view (``new_view``: False when the pose was refused, the
    object is cut by the image border or the pose is too close to a fused view's), the
    episode's renders, classifier calls and IK checks so far, and ``no_candidate`` (a
    baseline's IK check refused every pose it tried, so it stayed), so every table can be
    recomputed from the rows.
    """
    rows: list[dict[str, Any]] = []
    episode_of_object: dict[int, int] = {}
    for obj, pose in zip(starts["object"], starts["pose"], strict=True):
        obj = int(obj)
        episode = episode_of_object.get(obj, 0)
        episode_of_object[obj] = episode + 1
        obs, info = env.reset(options={"object": obj, "pose": pose})
        if hasattr(policy, "reset"):
            policy.reset(info)
        rows.append(_row(name, obj, episode, 0, info))
        for t in range(1, steps + 1):
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, _, info = env.step(action)
            rows.append(_row(name, obj, episode, t, info, getattr(policy, "no_candidate", False)))
            if terminated:
                break
        if progress:
            progress(1)
    return rows


def _row(
    policy: str,
    obj: int,
    episode: int,
    step: int,
    info: dict[str, Any],
    no_candidate: bool = False,
) -> dict[str, Any]:
    probs = np.asarray(info["probabilities"], dtype=np.float64)
    row: dict[str, Any] = {
        "policy": policy,
        "object": obj,
        "episode": episode,
        "step": step,
        "true_class": int(info["true_class"]),
        "predicted_class": int(info["predicted_class"]),
        "conf_true": float(info["conf_true"]),
        "cdiff": float(info["cdiff"]),
        "max_prob": float(probs.max()),
        "reachable": bool(info["reachable"]),
        "in_view": bool(info["in_view"]),
        "new_view": bool(info["new_view"]),
        "renders": int(info["renders"]),
        "classifier_calls": int(info["classifier_calls"]),
        "ik_checks": int(info.get("ik_checks", 0)),
        # a baseline found no acceptable candidate (all refused by the IK check) and stayed
        "no_candidate": bool(no_candidate),
    }
    row.update({c: float(v) for c, v in zip(POSE_COLUMNS, info["achieved_pose"], strict=True)})
    row.update({f"p{k}": float(p) for k, p in enumerate(probs)})
    return row
