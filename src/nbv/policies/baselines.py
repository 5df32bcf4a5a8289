"""Baseline policies with the same ``predict(obs, deterministic)`` interface as an SB3 model.

Each gets the evaluation env (``NextBestViewEnv``) so it can turn poses into actions; ``greedy`` and
``oracle`` also look ahead with the simulator (:meth:`NextBestViewEnv.look_ahead` renders and
classifies candidate poses, then puts the simulator back), and ``oracle`` uses the true label to
choose: it is an upper bound, not a deployable policy.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from nbv.classifier.metrics import confidence_difference
from nbv.geometry import axis_angle_to_quat, quat_multiply


class Knowledge(NamedTuple):
    """What a policy uses to act, beyond its own observations of the views it was shown."""

    label_in_observation: bool  # its observation needs the true class (C_diff, one-hot)
    label_in_choice: bool  # it picks its actions with the true class
    simulator_look_ahead: bool  # it renders poses it does not take

    @property
    def deployable(self) -> bool:
        """Could run on a real arm with an unknown object."""
        return not (self.label_in_observation or self.label_in_choice or self.simulator_look_ahead)


#: What each policy knows (shown in the report next to its numbers); the agent's depends on its
#: observation (:func:`knowledge`).
KNOWLEDGE = {
    "start_only": Knowledge(False, False, False),
    "random": Knowledge(False, False, False),
    "sweep": Knowledge(False, False, False),
    "greedy": Knowledge(False, False, True),
    "oracle": Knowledge(False, True, True),
}

#: What each policy does (shown in the report next to its numbers).
DESCRIPTIONS = {
    "agent": "the learned SAC policy",
    "start_only": "stays at the start pose (one view, repeated)",
    "random": "random poses from the scene's rotation sampler (scene.rotation_sampler) and uniform positions in the action box",
    "sweep": "a fixed sweep: the start pose turned about the vertical axis in equal steps",
    "greedy": "greedy one-step look-ahead over K rendered candidates, most confident view (uses the simulator)",
    "oracle": "best of K rendered candidates by the true-class confidence difference (uses the simulator and the label)",
}


def knowledge(policy: str, observation: str = "deployable") -> Knowledge:
    """What ``policy`` knows; for ``agent``, what its ``env.observation`` contains."""
    if policy == "agent":
        return Knowledge(observation != "deployable", False, False)
    return KNOWLEDGE[policy]


class Baseline:
    """Base class: ``reset(info)`` at the start of each episode, then ``predict`` per step."""

    name = "baseline"

    def __init__(self, env: Any, seed: int = 0, candidates: int = 8, steps: int = 10) -> None:
        if env.cfg.env.action_mode != "absolute":
            raise ValueError("baselines command absolute poses (env.action_mode=absolute)")
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.candidates = candidates
        self.steps = steps
        self.start_pose = np.zeros(7)
        self.t = 0

    def reset(self, info: dict[str, Any]) -> None:
        self.start_pose = np.asarray(info["achieved_pose"], dtype=np.float64)
        self.t = 0

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.t += 1
        return self.next_action(), None

    def next_action(self) -> np.ndarray:
        raise NotImplementedError


class StartOnly(Baseline):
    name = "start_only"

    def next_action(self) -> np.ndarray:
        return self.env.box.from_pose(self.start_pose)


class RandomViews(Baseline):
    name = "random"

    def next_action(self) -> np.ndarray:
        return self.env.box.from_pose(self.env.scene.sample_poses(self.rng, 1)[0])


class Sweep(Baseline):
    name = "sweep"

    def next_action(self) -> np.ndarray:
        turn = axis_angle_to_quat(
            np.array([0.0, 0.0, 1.0]), 2.0 * np.pi * self.t / (self.steps + 1)
        )
        pose = np.concatenate([self.start_pose[:3], quat_multiply(turn, self.start_pose[3:7])])
        return self.env.box.from_pose(pose)


class _LookAhead(Baseline):
    """Look ahead at K random candidate poses (drawn like ``random``'s) with the step's own move
    (:meth:`NextBestViewEnv.look_ahead`) and take the one with the best ``score`` among those the
    arm reaches with the object in view (the first candidate when none qualifies)."""

    def score(self, probs: np.ndarray) -> float:
        raise NotImplementedError

    def next_action(self) -> np.ndarray:
        env = self.env
        poses = env.scene.sample_poses(self.rng, self.candidates)
        actions = [env.box.from_pose(pose) for pose in poses]
        best, best_score = actions[0], -np.inf
        for a in actions:
            seen = env.look_ahead(a)
            if seen.probabilities is None or not seen.in_view:
                continue
            s = self.score(seen.probabilities)
            if s > best_score:
                best, best_score = a, s
        self.scored = best_score  # the executed view's score (tests)
        return best


class Greedy(_LookAhead):
    name = "greedy"

    def score(self, probs: np.ndarray) -> float:
        return float(np.max(probs))


class Oracle(_LookAhead):
    name = "oracle"

    def score(self, probs: np.ndarray) -> float:
        return float(confidence_difference(probs, self.env.true_class))


BASELINES: dict[str, type[Baseline]] = {
    cls.name: cls for cls in (StartOnly, RandomViews, Sweep, Greedy, Oracle)
}
