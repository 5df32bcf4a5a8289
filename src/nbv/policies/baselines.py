"""Baseline policies with the same ``predict(obs, deterministic)`` interface as an SB3 model.

Each gets the evaluation env (``NextBestViewEnv``) so it can turn poses into actions; ``greedy`` and
``oracle`` also look ahead with the simulator (:meth:`NextBestViewEnv.look_ahead` renders and
classifies candidate poses, then puts the simulator back), and ``oracle`` uses the true label to
choose: it is an upper bound, not a deployable policy.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from nbv.classifier.metrics import confidence_difference, fuse_probabilities
from nbv.geometry import axis_angle_to_quat, quat_multiply
from nbv.policies.registry import Cost, EvalContext, Knowledge, Policy


class Baseline(Policy):
    """Base class: ``reset(info)`` at the start of each episode, then ``predict`` per step.

    ``no_candidate`` is True after a step where the policy found no acceptable pose (every pose
    it tried was refused by the IK check) and stayed where it was; the rollout records it."""

    def __init__(
        self,
        env: Any,
        seed: int = 0,
        candidates: int = 8,
        steps: int = 10,
        reach_tries: int = 20,
    ) -> None:
        if env.cfg.env.action_mode != "absolute":
            raise ValueError("baselines command absolute poses (env.action_mode=absolute)")
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.candidates = candidates
        self.steps = steps
        self.reach_tries = reach_tries
        self.start_pose = np.zeros(7)
        self.pose = np.zeros(7)  # the achieved pose now
        self.t = 0
        self.no_candidate = False

    @classmethod
    def build(cls, ctx: EvalContext, **kwargs: Any) -> Baseline:
        e = ctx.cfg.eval
        return cls(
            ctx.env,
            seed=ctx.cfg.seed,
            candidates=e.greedy_candidates,
            steps=e.steps,
            reach_tries=e.reach_tries,
            **kwargs,
        )

    def reset(self, info: dict[str, Any]) -> None:
        self.start_pose = np.asarray(info["achieved_pose"], dtype=np.float64)
        self.pose = self.start_pose.copy()
        self.t = 0

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.t += 1
        self.no_candidate = False
        self.pose = self.env.achieved_pose
        return self.next_action(), None

    def next_action(self) -> np.ndarray:
        raise NotImplementedError

    def stay(self) -> np.ndarray:
        """The action that keeps the arm where it is (no new view, but nothing refused)."""
        self.no_candidate = True
        return self.env.box.from_pose(self.pose)

    def first_reachable(
        self, poses: Iterable[np.ndarray], chosen: Callable[[int], None] | None = None
    ) -> np.ndarray:
        """The first of ``poses`` (at most ``reach_tries``) the arm's IK check accepts, as an
        action (``chosen`` is told its index); none: stay."""
        for i, pose in enumerate(itertools.islice(poses, self.reach_tries)):
            action = self.env.box.from_pose(pose)
            if self.env.check_reachable(action):
                if chosen is not None:
                    chosen(i)
                return action
        return self.stay()


class StartOnly(Baseline):
    name = "start_only"
    description = "stays at the start pose (one view, repeated)"
    cost = Cost(renders="1", ik_checks="0")

    def next_action(self) -> np.ndarray:
        return self.env.box.from_pose(self.start_pose)


class RandomViews(Baseline):
    name = "random"
    description = "random poses (scene.rotation_sampler, uniform positions in the action box), each checked with the arm's IK first; the first reachable one is commanded (eval.reach_tries)"
    cost = Cost(renders="1", ik_checks="1 .. reach_tries")

    def next_action(self) -> np.ndarray:
        draws = (self.env.scene.sample_poses(self.rng, 1)[0] for _ in itertools.count())
        return self.first_reachable(draws)


def turned(pose: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``pose`` with its orientation turned by the quaternion ``rotation`` (in the world frame,
    about the object's origin): the same position."""
    return np.concatenate([pose[:3], quat_multiply(rotation, pose[3:7])])


class _SweepTurns(Baseline):
    """The sweep's turns: at action t, the start pose turned about the vertical axis by
    t / (steps + 1) of a full turn."""

    def angle(self) -> float:
        return 2.0 * np.pi * self.t / (self.steps + 1)


class Sweep(_SweepTurns):
    """The sweep's turn of this step; when the arm cannot reach it, the nearest turn (about the
    same axis, 5 degrees further each try, alternating sides) it can."""

    name = "sweep"
    description = "the start pose turned about the vertical axis in equal steps, each turn checked with the arm's IK; an unreachable turn is replaced by the nearest reachable one"
    cost = Cost(renders="1", ik_checks="1 .. reach_tries")

    def next_action(self) -> np.ndarray:
        z = np.array([0.0, 0.0, 1.0])
        offsets = (
            np.radians(5.0) * (1 + j // 2) * (1 if j % 2 == 0 else -1) for j in itertools.count()
        )
        turns = itertools.chain([0.0], offsets)
        return self.first_reachable(
            turned(self.start_pose, axis_angle_to_quat(z, self.angle() + d)) for d in turns
        )


class FixedTour(Baseline):
    """A fixed sequence of view changes relative to the start pose (as MVSelect chooses a second
    view), chosen on the validation starts and then applied unchanged, label-free.

    ``tour`` holds, for each action t, the library's turns in the order of preference the
    selection gave (:func:`nbv.policies.tour.choose_tour`); at test the first the arm reaches
    (IK check, at most ``reach_tries``) that is not within ``env.new_view_min_rotation_deg`` of
    a turn this episode took (itself included) is commanded."""

    name = "fixed_tour"
    description = "a fixed sequence of turns of the start pose, chosen by the run's classifier on the validation starts, applied unchanged at test (IK-checked, the next-ranked turn when one is unreachable)"
    cost = Cost(renders="1", ik_checks="1 .. reach_tries")

    @classmethod
    def inputs(cls, ctx: EvalContext) -> dict[str, Any]:
        from nbv.policies.tour import tour_inputs

        return {"tour": tour_inputs(ctx)}

    @classmethod
    def build(cls, ctx: EvalContext, **kwargs: Any) -> Baseline:
        from nbv.policies.tour import evaluation_tour

        return super().build(ctx, tour=evaluation_tour(ctx), **kwargs)

    def __init__(self, env: Any, tour: dict[str, Any], **kwargs: Any) -> None:
        from nbv.policies.tour import too_close

        super().__init__(env, **kwargs)
        self.library = np.asarray(tour["library"], dtype=np.float64)
        self.ranking = [list(map(int, r)) for r in tour["ranking"]]
        # a turn too close to one taken brings no new view: it is passed over like a taken one
        self.close = too_close(self.library, env.new_view_thresholds()[0])
        self.taken: set[int] = set()

    def reset(self, info: dict[str, Any]) -> None:
        super().reset(info)
        self.taken = set()

    def next_action(self) -> np.ndarray:
        ranking = self.ranking[min(self.t, len(self.ranking)) - 1]
        fresh = [r for r in ranking if not any(self.close[r, t] for t in self.taken)]
        return self.first_reachable(
            (turned(self.start_pose, self.library[r]) for r in fresh),
            chosen=lambda i: self.taken.add(fresh[i]),
        )


class RandomBlind(Baseline):
    name = "random_blind"
    description = "random poses commanded without checking reachability (the paper's random baseline; refused poses waste the action)"
    cost = Cost(renders="1", ik_checks="0")

    def next_action(self) -> np.ndarray:
        return self.env.box.from_pose(self.env.scene.sample_poses(self.rng, 1)[0])


class SweepBlind(_SweepTurns):
    name = "sweep_blind"
    description = "the fixed sweep commanded without checking reachability"
    cost = Cost(renders="1", ik_checks="0")

    def next_action(self) -> np.ndarray:
        turn = axis_angle_to_quat(np.array([0.0, 0.0, 1.0]), self.angle())
        return self.env.box.from_pose(turned(self.start_pose, turn))


class _LookAhead(Baseline):
    """Look ahead at K random candidate poses (drawn like ``random_blind``'s) with the step's own move
    (:meth:`NextBestViewEnv.look_ahead`) and take the one with the best ``score`` among those that
    bring a new view (reached, in view, not seen before); when none does, a reachable one; when
    the arm reaches none of the K, it stays (``no_candidate``): a refused candidate is never
    commanded."""

    def score(self, probs: np.ndarray) -> float:
        raise NotImplementedError

    def next_action(self) -> np.ndarray:
        env = self.env
        poses = env.scene.sample_poses(self.rng, self.candidates)
        actions = [env.box.from_pose(pose) for pose in poses]
        best, best_score, reachable = None, -np.inf, None
        for a in actions:
            seen = env.look_ahead(a)
            if seen.reachable and reachable is None:
                reachable = a
            if seen.probabilities is None or not seen.new_view:
                continue
            s = self.score(seen.probabilities)
            if s > best_score:
                best, best_score = a, s
        self.scored = best_score  # the executed view's score (tests)
        if best is not None:
            return best
        return reachable if reachable is not None else self.stay()


class Greedy(_LookAhead):
    name = "greedy"
    description = "greedy one-step look-ahead over K rendered candidates, most confident single view (uses the simulator)"
    knows = Knowledge(False, False, True)
    cost = Cost(renders="1 + K", ik_checks="K (the look-ahead's IK solves)")

    def score(self, probs: np.ndarray) -> float:
        return float(np.max(probs))


class GreedyFused(_LookAhead):
    """Scores a candidate by the fused belief it would give: the largest class probability of
    the product of the episode's fused probabilities and the candidate view's (label-free)."""

    name = "greedy_fused"
    description = "greedy one-step look-ahead over K rendered candidates, the one whose view makes the fused belief most confident (uses the simulator)"
    knows = Knowledge(False, False, True)
    cost = Cost(renders="1 + K", ik_checks="K (the look-ahead's IK solves)")
    reference = True  # shown beside the label-free policies

    def score(self, probs: np.ndarray) -> float:
        fused = self.env.fused_probabilities
        return float(np.max(fuse_probabilities([fused, probs])))


class Oracle(_LookAhead):
    name = "oracle"
    description = "best of K rendered candidates by the true-class confidence difference (uses the simulator and the label)"
    knows = Knowledge(False, True, True)
    cost = Cost(renders="1 + K", ik_checks="K (the look-ahead's IK solves)")

    def score(self, probs: np.ndarray) -> float:
        return float(confidence_difference(probs, self.env.true_class))
