"""The next-best-view environment (paper Sec. III), a Gymnasium env registered as
``nbv/NextBestView-v0``."""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nbv.classifier.metrics import confidence_difference, fuse_probabilities
from nbv.config import ExperimentConfig
from nbv.env.action_box import ActionBox
from nbv.env.factory import check_classifier_fits, load_classifier, resolve_env_config
from nbv.errors import ConfigError
from nbv.geometry import (
    VIEW_CELLS,
    normalize_quat,
    quat_angle_deg,
    quat_multiply,
    rotvec_to_quat,
    view_sphere_coverage,
)
from nbv.sim.scene import PoseResult, Scene, SceneState, View

#: the constructor's arguments (the keys an RLlib env_config may have)
_ARGUMENTS = (
    "config",
    "classifier",
    "run",
    "overrides",
    "render_mode",
    "threads",
    "agent",
    "render_size",
    "env_index",
)


class Preview(NamedTuple):
    """What :meth:`NextBestViewEnv.look_ahead` saw for one action."""

    reachable: bool  # False: the step would be refused (with unreachable=closest: never)
    in_view: bool
    probabilities: np.ndarray | None  # None: the pose would be refused (no new view)
    achieved_pose: np.ndarray
    new_view: bool = False  # the step would bring a new view (reached, in view, not seen)


class ProbabilityModel(Protocol):
    """Anything that maps uint8 images (N, H, W, 3) to class probabilities (N, C)."""

    def predict_proba(self, images_uint8_nhwc: np.ndarray) -> np.ndarray: ...


def compute_reward(
    cdiff: float,
    first_step: bool,
    in_view: bool,
    moved: bool,
    cfg: Any,
    fused_gain: float = 0.0,
) -> tuple[float, dict[str, float]]:
    """Reward and its terms (paper: r = C_diff(O_target) in [-1, 1]; released code: x10, 0 on an
    episode's first step, -10 when the object is not fully in view).

    ``moved``: False when the pose was refused (the arm stayed). ``env.reward: fused_gain``
    rewards ``fused_gain``, the change of C_diff of the fused probabilities this step made, in
    place of the view's own C_diff (``first_step_reward`` applies to ``cdiff`` only: over an
    episode the gains add up to the fused C_diff at its end minus the start view's).

    Returns ``(reward, terms)``; the terms go into ``info["reward_terms"]``.
    """
    terms = {cfg.reward: 0.0, "out_of_view": 0.0, "unreachable": 0.0}
    if not moved:
        terms["unreachable"] = float(cfg.unreachable_penalty)
    elif not in_view:
        terms["out_of_view"] = float(cfg.out_of_view_penalty)
    elif cfg.reward == "fused_gain":
        terms["fused_gain"] = float(cfg.reward_scale) * float(fused_gain)
    elif not (first_step and cfg.first_step_reward == "zero"):
        terms["cdiff"] = float(cfg.reward_scale) * float(cdiff)
    return float(sum(terms.values())), terms


class NextBestViewEnv(gym.Env):
    """Move the held object to the pose that makes the classifier sure of the true class.

    ## Description
    A robot arm (robot mode) holds one TEOS L1 object in front of a static camera, or the object
    floats alone at the pose (objects mode). Each step commands a new pose; the scene is rendered
    and classified by a frozen BasicNet, and the reward is its confidence difference
    C_diff = C(true) - max_other C (Korbach et al., Sec. III).

    ## Action Space
    ``Box(-1, 1, (7,), float32)``. ``absolute`` (paper): the first 3 map linearly onto the action
    box (camera eye + [0.4..0.8, -0.05..0.05, -0.05..0.05] m), the last 4 are a quaternion
    (normalised; a zero vector means the identity). ``delta``: the first 3 times
    ``delta_position_m`` move the object (clipped to the box), the next 3 times
    ``delta_rotation_deg`` are a rotation vector applied to the current orientation, the last one is
    unused. Values outside [-1, 1] are clipped and counted in ``info["action_clipped"]``; NaN or
    inf raise ``ValueError``.

    ## Observation Space
    ``Box(float32)``: the achieved pose (position scaled so the action box is [-1, 1]^3, clipped to
    [-2, 2]; quaternion) followed by: ``paper`` - C_diff (1; needs the true label);
    ``paper_code`` - C_diff and the true class one-hot (as the released code); ``deployable`` -
    the class probabilities (n; no ground truth), fused over the episode's new views (the start
    view and each reached, in-view step's) if ``fuse_probabilities``. With ``step_features``, 9
    more: 1 if the last step did not reach its commanded pose (refused, or missed with
    ``unreachable: closest``), that commanded pose (position scaled as above, quaternion), and
    the fraction of the episode left; so a refused step changes what the agent sees. With
    ``view_memory``, 14 more: which cells of the view sphere (a cube's faces and corners, in the
    object's frame) the episode's fused views cover (:func:`nbv.geometry.view_sphere_coverage`).

    ## Rewards
    ``reward_scale * C_diff`` (default 10, range [-10, 10]); ``out_of_view_penalty`` (default -10)
    when the image border cuts the object; ``unreachable_penalty`` when the pose is refused; 0 on
    an episode's first step when ``first_step_reward == "zero"`` (released code). With
    ``reward: fused_gain``: ``reward_scale`` times the change of the fused probabilities' C_diff
    (what the view adds to the episode's decision). The label enters the reward only, never the
    deployable observation. The terms are in ``info["reward_terms"]``.

    ## Info
    Per step: the probabilities of the current view (and fused), the label-based C_diff and
    true-class confidence, the commanded and achieved pose, ``reachable`` (the arm reached the
    commanded pose), ``refused`` (it did not move: the view is unchanged; with ``unreachable:
    closest`` never, the arm goes to the closest pose and the miss is in
    ``position_error_m``/``orientation_error_deg``), ``in_view``, ``new_view`` (this step brought a new view that was fused:
    reached, in view, and at least ``env.new_view_min_rotation_deg`` or
    ``env.new_view_min_position_m`` from the pose of every view fused before), and the
    episode's ``renders``, ``classifier_calls`` (:meth:`look_ahead` included) and ``ik_checks``
    (IK solves outside the steps: :meth:`check_reachable` and :meth:`look_ahead`) so far.

    ## Starting State
    The next object (``object_order``: ascending, descending or random) at a random pose of the
    action box that the arm reaches and where the object is in view; the start view is rendered and
    classified once.

    ## Episode End
    ``truncated`` after ``steps_per_episode`` steps; ``terminated`` when
    ``confidence_threshold > 0`` and the true-class confidence reaches it (the paper's stopping rule).

    ## Arguments
    ``config``: an :class:`~nbv.config.ExperimentConfig`, a preset name or YAML path (default:
    the run's own ``config.yaml`` when ``run`` has one, else ``quick``); ``agent``: the name of
    an agent of ``run``, whose own config (``agents/<agent>/config.yaml``) the env is then made
    with, the env that agent was trained in; ``classifier``: a :class:`ProbabilityModel` or a
    checkpoint path (default: the run's ``classifiers/<env.classifier>/best.pt``); ``run``: the
    run folder; ``overrides``: ``key=value`` strings applied on top; ``render_size``: the side of
    the ``rgb_array`` frame (px); ``env_index``: this env's index in a vector of envs (the
    ascending and descending object cycles start ``env_index`` objects further on, so the envs
    hold different objects). ``config`` may also be a dict of these arguments, as RLlib passes
    its ``env_config`` (its worker and vector index give ``env_index``).

    A classifier trained on other images is refused before any step: another image size
    (checkpoints store theirs), another number or set of classes, or, for the run's own
    classifier, another view or window than the run's image sets.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}
    _spec: Any = None

    def __init__(
        self,
        config: ExperimentConfig | str | Mapping[str, Any] | None = None,
        classifier: ProbabilityModel | str | Path | None = None,
        run: str | Path | None = None,
        overrides: tuple[str, ...] | list[str] = (),
        render_mode: str | None = None,
        threads: int = 0,
        agent: str | None = None,
        render_size: int = 480,
        env_index: int = 0,
    ) -> None:
        super().__init__()
        if isinstance(config, Mapping):  # RLlib: cls(env_config)
            args = dict(config)
            index = 2**10 * int(getattr(config, "worker_index", 0)) + int(
                getattr(config, "vector_index", 0)
            )
            unknown = sorted(set(args) - set(_ARGUMENTS))
            if unknown:
                raise ConfigError(
                    f"env_config: unknown key(s) {', '.join(map(repr, unknown))} (allowed: "
                    f"{', '.join(_ARGUMENTS)})"
                )
            args.setdefault("env_index", index)
            self.__init__(**args)  # type: ignore[misc]
            return
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode: invalid value {render_mode!r} (allowed: None, "
                f"{', '.join(self.metadata['render_modes'])})"
            )
        if render_size < 16:
            raise ValueError(f"render_size: invalid value {render_size} (allowed: >= 16 px)")
        self.cfg = resolve_env_config(config, run, agent, overrides)
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.env_index = int(env_index)
        self.classifier = load_classifier(self.cfg, classifier, run, threads)
        self.scene = Scene(self.cfg.scene)
        self.n_classes = self.scene.n_classes
        check_classifier_fits(
            self.cfg, self.classifier, self.scene.object_set.names, run, classifier
        )
        e = self.cfg.env
        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        extra = {"paper": 1, "paper_code": 1 + self.n_classes, "deployable": self.n_classes}[
            e.observation
        ]
        # step features: missed/refused flag, commanded position and quaternion, time left
        step_lo, step_hi = [0.0, *[-2.0] * 3, *[-1.0] * 4, 0.0], [1.0, *[2.0] * 3, *[1.0] * 5]
        low = np.concatenate(
            [
                np.full(3, -2.0),
                np.full(4, -1.0),
                np.full(extra, -1.0 if e.observation != "deployable" else 0.0),
                step_lo if e.step_features else [],
                np.zeros(len(VIEW_CELLS) if e.view_memory else 0),
            ]
        )
        high = np.concatenate(
            [
                np.full(3, 2.0),
                np.ones(4),
                np.ones(extra),
                step_hi if e.step_features else [],
                np.ones(len(VIEW_CELLS) if e.view_memory else 0),
            ]
        )
        self.observation_space = spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self.box = ActionBox(self.scene.box_lo_m, self.scene.box_hi_m)
        self._eye = np.asarray(self.cfg.scene.camera.eye_m, dtype=np.float64)
        self._episode = -1
        self._episode_start: dict[str, Any] = {}
        self._object = 0
        self._steps = 0
        self._view: View | None = None
        self._probs = np.full(self.n_classes, 1.0 / self.n_classes)
        self._fused = self._probs.copy()
        self._pending = ""  # "reset" / "step" between begin_* and end_*
        self._needs_probs = False  # begin_step returned a view to classify
        self._clipped = 0
        self._last_reward = 0.0
        self._new_view = False  # the last classified image was a new view (fused)
        self._fused_poses: list[np.ndarray] = []  # where the fused views were seen from
        # this step executes a look-ahead: the probabilities of its view are known already
        self._preview_probs: np.ndarray | None = None
        self._renders = 0  # this episode's renders and classifications (look-ahead included)
        self._calls = 0
        self._ik_checks = 0  # this episode's IK solves outside its steps (checks, look-ahead)
        # check_reachable's solutions: a step with the same action executes them
        self._checked: dict[bytes, tuple[PoseResult, SceneState]] = {}
        self._previews: dict[
            bytes, tuple[PoseResult, View | None, SceneState, np.ndarray | None]
        ] = {}

    # ------------------------------------------------------------------ action -> pose
    def action_to_pose(self, action: np.ndarray) -> np.ndarray:
        """The commanded world pose (7,) for a (clipped) action."""
        if self.cfg.env.action_mode == "absolute":
            return self.box.to_pose(action)
        assert self._view is not None
        current = self._view.pose.achieved
        pos = np.clip(
            current[:3] + action[:3] * self.cfg.env.delta_position_m, self.box.lo, self.box.hi
        )
        rot = rotvec_to_quat(action[3:6] * np.radians(self.cfg.env.delta_rotation_deg))
        quat = normalize_quat(quat_multiply(rot, current[3:7]))
        return np.concatenate([pos, quat])

    def _check_action(self, action: Any) -> tuple[np.ndarray, int]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(f"action must have 7 numbers, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        clipped = int(np.count_nonzero((a < -1.0) | (a > 1.0)))
        return np.clip(a, -1.0, 1.0), clipped

    # ------------------------------------------------------------------ observe
    def _move(self, pose: np.ndarray) -> PoseResult:
        """A step's move: from the current joints, ``env.step_ik_restarts`` random restarts; a
        pose the arm cannot reach is refused (the arm stays where it is), or with
        ``env.unreachable: closest`` the arm goes to the closest pose the IK found."""
        return self.scene.move_to(
            pose,
            warm_start=True,
            refuse_unreachable=self.cfg.env.unreachable == "refuse",
            restarts=self.cfg.env.step_ik_restarts,
        )

    def _moved(self, result: PoseResult) -> bool:
        """Whether a step's move brought the arm somewhere new (False: refused)."""
        return result.reachable or self.cfg.env.unreachable == "closest"

    def _observe(self, result: PoseResult) -> View:
        visibility = self.cfg.env.visible_fraction
        self._renders += 2 if visibility and self.scene.arm is not None else 1  # + object alone
        return self.scene.observe(result, visibility=visibility)

    def look_ahead(self, action: Any) -> Preview:
        """What ``step(action)`` would see now, without taking the step.

        The same move as a step (refusal, ``env.step_ik_restarts``, warm start from the current
        joints), rendered and classified; then the arm and the object are put back exactly as
        they were. A ``step`` with the same action right after executes the previewed solution
        (its joints, its view and its probabilities), not a new IK solve or forward (with the
        two-phase API the caller classifies that view again; it is not counted). The renders and
        classifications count in
        ``info["renders"]`` and ``info["classifier_calls"]``. Used by the look-ahead baselines;
        it needs the simulator, which a deployed system does not have.
        """
        if self._view is None or self._pending:
            raise RuntimeError("look_ahead() needs reset() first and no step half done")
        a, _ = self._check_action(action)
        before = self.scene.state()
        self._ik_checks += self.scene.arm is not None  # an IK solve (objects mode: none)
        try:
            result = self._move(self.action_to_pose(a))
            view, probs = None, None
            if self._moved(result):
                view = self._observe(result)
                probs = np.asarray(
                    self.classifier.predict_proba(view.image[None])[0], dtype=np.float64
                )
                self._calls += 1
            after = self.scene.state()
        finally:
            self.scene.restore(before)
        self._previews[a.tobytes()] = (result, view, after, probs)
        in_view = bool(view is not None and view.in_view)
        return Preview(
            self._moved(result),
            in_view,
            probs,
            result.achieved.copy(),
            in_view and not self._seen_from(result.achieved),
        )

    def check_reachable(self, action: Any) -> bool:
        """Whether the arm reaches the pose of ``action`` now: the step's own IK solve (from
        the current joints, ``env.step_ik_restarts``), then the arm is put back. No render, no
        classifier, no label: what a real arm's controller checks before it moves. A ``step``
        with the same action right after executes that solution (no second solve). Counted in
        ``info["ik_checks"]``. In objects mode every pose is reachable (nothing is counted).
        With ``env.unreachable: closest`` a step to a pose the check turns down still moves
        (to the closest pose the IK found), but the check says the same as with ``refuse``:
        whether the arm reaches the pose itself, so a baseline that commands only checked
        poses commands the same poses in both envs."""
        if self._view is None or self._pending:
            raise RuntimeError("check_reachable() needs reset() first and no step half done")
        a, _ = self._check_action(action)
        if self.scene.arm is None:  # objects mode: no arm, nothing to check
            return True
        key = a.tobytes()
        if key in self._checked:
            return self._checked[key][0].reachable
        self._ik_checks += 1
        before = self.scene.state()
        try:
            result = self._move(self.action_to_pose(a))
            after = self.scene.state()
        finally:
            self.scene.restore(before)
        self._checked[key] = (result, after)
        return result.reachable

    def _classified(self, probs: np.ndarray | None) -> None:
        """Take the classifier's probabilities for the view just rendered (None: no new image).

        Only new views are fused: the start view, and a step's view when the arm reached the
        pose, the object is fully in view and no fused view was seen from that pose (a refused
        step keeps the old view; a cut-off view is classified, but not fused; the same pose
        again is the same view)."""
        assert self._view is not None
        if probs is None:
            self._new_view = False
            return
        self._calls += 0 if self._preview_probs is not None else 1
        self._probs = np.asarray(probs, dtype=np.float64).reshape(self.n_classes)
        pose = self._view.pose.achieved
        if self._steps == 0:
            self._new_view = True
            self._fused, self._fused_poses = self._probs.copy(), [pose]
        else:
            self._new_view = self._view.in_view and not self._seen_from(pose)
            if self._new_view:
                self._fused = fuse_probabilities([self._fused, self._probs])
                self._fused_poses.append(pose)

    def new_view_thresholds(self) -> tuple[float, float]:
        """(degrees, metres): a view is new when its orientation differs by at least the first
        or its position by at least the second from every fused view's
        (``env.new_view_min_rotation_deg`` / ``_position_m``; -1: twice the IK tolerances)."""
        e, arm = self.cfg.env, self.cfg.scene.arm
        deg = e.new_view_min_rotation_deg
        metres = e.new_view_min_position_m
        return (
            2 * arm.orientation_tolerance_deg if deg == -1 else deg,
            2 * arm.position_tolerance_m if metres == -1 else metres,
        )

    def _seen_from(self, pose: np.ndarray) -> bool:
        """Whether a fused view was seen from nearly this pose (closer than both
        :meth:`new_view_thresholds`): a turn of a few degrees or a shift of a few millimetres
        is the same view, not a new one."""
        deg, metres = self.new_view_thresholds()
        # the rule before the thresholds (-1): within the tolerances, inclusive
        near = operator.le if self.cfg.env.new_view_min_rotation_deg == -1 else operator.lt
        fused = np.asarray(self._fused_poses)  # one comparison for all of them (each a row)
        close = near(np.linalg.norm(fused[:, :3] - pose[:3], axis=-1), metres)
        return bool(np.any(close & near(quat_angle_deg(fused[:, 3:], pose[3:]), deg)))

    def _classify(self, image: np.ndarray | None) -> np.ndarray | None:
        return None if image is None else self.classifier.predict_proba(image[None])[0]

    @property
    def view_image(self) -> np.ndarray | None:
        """The classifier's current view (H, W, 3) uint8: after a refused step, the old one."""
        return None if self._view is None else self._view.image.copy()

    @property
    def achieved_pose(self) -> np.ndarray:
        """Where the object is now (7,): the last reached pose (after a refused step, the old)."""
        assert self._view is not None
        return self._view.pose.achieved.copy()

    @property
    def fused_probabilities(self) -> np.ndarray:
        """The class probabilities fused over the episode's new views so far (C,)."""
        return self._fused.copy()

    @property
    def true_class(self) -> int:
        return self._object

    @property
    def cdiff(self) -> float:
        return float(confidence_difference(self._probs, self._object))

    def _get_obs(self) -> np.ndarray:
        assert self._view is not None
        pose = self._view.pose.achieved
        pos = self.box.normalise(pose[:3])
        e = self.cfg.env
        if e.observation == "paper":
            extra = [self.cdiff]
        elif e.observation == "paper_code":
            extra = [self.cdiff, *np.eye(self.n_classes)[self._object]]
        else:
            extra = list(self._fused if e.fuse_probabilities else self._probs)
        if e.step_features:
            commanded = self._view.pose.commanded
            extra += [
                0.0 if self._view.pose.reachable else 1.0,
                *self.box.normalise(commanded[:3]),
                *commanded[3:7],
                1.0 - self._steps / e.steps_per_episode,
            ]
        if e.view_memory:
            extra += list(view_sphere_coverage(np.asarray(self._fused_poses), self._eye))
        return np.concatenate([pos, pose[3:7], extra]).astype(np.float32)

    def _get_info(self) -> dict[str, Any]:
        assert self._view is not None
        v = self._view
        info = {
            "true_class": self._object,
            "predicted_class": int(np.argmax(self._probs)),
            "probabilities": self._probs.astype(np.float32),
            "fused_probabilities": self._fused.astype(np.float32),
            "cdiff": self.cdiff,
            "conf_true": float(self._probs[self._object]),
            "achieved_pose": v.pose.achieved.copy(),
            "commanded_pose": v.pose.commanded.copy(),
            "position_error_m": v.pose.position_error_m,
            "orientation_error_deg": v.pose.orientation_error_deg,
            "reachable": v.pose.reachable,
            "refused": not self._moved(v.pose),
            "in_view": v.in_view,
            "step": self._steps,
            "new_view": self._new_view,
            "renders": self._renders,
            "classifier_calls": self._calls,
            "ik_checks": self._ik_checks,
        }
        if self.cfg.env.visible_fraction:
            info["visible_fraction"] = v.visible_fraction
        return info

    # ------------------------------------------------------------------ gym API
    @property  # type: ignore[override]
    def spec(self) -> Any:
        """gymnasium's spec, with ``max_episode_steps`` = ``env.steps_per_episode``: the env ends
        its episodes itself (truncated), so no TimeLimit wrapper is needed, but tools read it."""
        return self._spec

    @spec.setter
    def spec(self, value: Any) -> None:
        if value is not None and value.max_episode_steps is None:
            value = dataclasses.replace(value, max_episode_steps=self.cfg.env.steps_per_episode)
        self._spec = value

    def _next_object(self) -> int:
        order = self.cfg.env.object_order
        k = self._episode + self.env_index
        if order == "ascending":
            return k % self.n_classes
        if order == "descending":
            return self.n_classes - 1 - k % self.n_classes
        return int(self.np_random.integers(self.n_classes))

    def start_pose(self) -> np.ndarray:
        """A random start pose the arm reaches and where the object is fully in view."""
        return self._start().commanded

    def _start(self) -> PoseResult:
        arm = self.scene.arm
        for _ in range(200):
            pose = self.scene.sample_poses(self.np_random, 1)[0]
            # cheap tests first (a projection, a distance): IK only for poses that can qualify;
            # no random restarts, since drawing another pose is cheaper than restarting the IK
            if not self.scene.in_view(pose) or (arm is not None and arm.clearly_unreachable(pose)):
                continue
            result = self.scene.move_to(pose, warm_start=False, restarts=0)
            if result.reachable and self.scene.in_view():
                return result
        raise ConfigError(
            "env: no reachable in-view start pose in 200 tries; check scene.box_min_m/box_max_m and scene.arm"
        )

    def episode_start(self) -> dict[str, Any]:
        """What the current episode's reset drew from (its episode index and the generator's
        state before the draws), as JSON: :meth:`replay_episode_start` makes the next unseeded
        reset start the same episode again (an agent's checkpoint resumes bit-identically)."""
        return self._episode_start

    def replay_episode_start(self, state: dict[str, Any]) -> None:
        """Make the next ``reset()`` without a seed draw the episode ``state`` describes."""
        self.np_random.bit_generator.state = state["rng"]
        self._episode = int(state["episode"])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """``options``: ``object`` (class index) and ``pose`` (7) fix the episode (evaluation)."""
        image = self.begin_reset(seed=seed, options=options)
        return self.end_reset(self._classify(image))

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        image = self.begin_step(action)
        if self._preview_probs is not None:  # a look-ahead classified this very view already
            return self.end_step(self._preview_probs)
        return self.end_step(self._classify(image))

    # Two-phase reset and step, for a vector env that classifies the views of all its
    # environments in one batched forward (nbv.env.BatchedVecEnv): ``begin_*`` moves and renders
    # and returns the view to classify (None: nothing new), ``end_*`` takes its probabilities.
    def begin_reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> np.ndarray:
        """Start an episode up to the render; the start view (H, W, 3) to classify."""
        super().reset(seed=seed)
        if seed is not None:
            self._episode = -1
        self._episode_start = {"episode": self._episode, "rng": self.np_random.bit_generator.state}
        self._episode += 1
        options = options or {}
        self._object = int(options["object"]) if "object" in options else self._next_object()
        self.scene.set_object(self._object)
        self._steps = 0
        self._renders = self._calls = self._ik_checks = 0
        self._preview_probs = None
        self._previews.clear()
        self._checked.clear()
        if "pose" in options:
            pose = np.asarray(options["pose"], dtype=np.float64)
            self._view = self._observe(self.scene.move_to(pose, warm_start=False))
        else:  # the start pose search has already moved the arm there
            self._view = self._observe(self._start())
        self._pending = "reset"
        return self._view.image

    def end_reset(self, probs: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Finish :meth:`begin_reset` with the start view's class probabilities."""
        self._expect("reset")
        if probs is None:
            raise ValueError("end_reset needs the start view's probabilities")
        self._classified(probs)
        return self._get_obs(), self._get_info()

    def begin_step(self, action: Any) -> np.ndarray | None:
        """Apply ``action`` up to the render; the new view to classify, or None when the pose
        was refused and the view is unchanged."""
        if self._view is None or self._pending == "reset":
            raise RuntimeError("call reset() before step()")
        if self._pending:
            raise RuntimeError(f"end_{self._pending}() must come before the next begin_step()")
        a, clipped = self._check_action(action)
        self._steps += 1
        self._clipped = clipped
        previewed = self._previews.pop(a.tobytes(), None)
        checked = self._checked.pop(a.tobytes(), None)
        self._previews.clear()  # the arm moves: every other preview is stale
        self._checked.clear()
        if previewed is None and checked is not None:  # check_reachable solved it already
            result, state = checked
            if self._moved(result):
                self.scene.restore(state)
            view = self._observe(result) if self._moved(result) else None
            self._preview_probs = None
        elif previewed is None:
            result = self._move(self.action_to_pose(a))
            view = self._observe(result) if self._moved(result) else None
            self._preview_probs = None
        else:
            result, view, state, self._preview_probs = previewed
            if view is not None:
                self.scene.restore(state)
        assert self._view is not None
        # a pose the arm cannot reach is refused: the arm stays, the view is unchanged (no
        # render, no classification, nothing new to fuse), and the reward is the penalty
        self._view = self._view._replace(pose=result) if view is None else view
        image = None if view is None else view.image
        self._pending = "step"
        self._needs_probs = image is not None
        return image

    def end_step(
        self, probs: np.ndarray | None
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Finish :meth:`begin_step` with the new view's probabilities (None when it returned None)."""
        if self._pending == "step" and (probs is not None) != self._needs_probs:
            raise ValueError(
                "end_step needs the new view's probabilities"
                if self._needs_probs
                else "end_step got probabilities, but begin_step returned no new view (None)"
            )
        self._expect("step")
        assert self._view is not None
        fused_before = confidence_difference(self._fused, self._object)
        self._classified(probs)
        reward, terms = compute_reward(
            self.cdiff,
            self._steps == 1,
            self._view.in_view,
            self._moved(self._view.pose),
            self.cfg.env,
            fused_gain=float(confidence_difference(self._fused, self._object) - fused_before),
        )
        e = self.cfg.env
        terminated = (
            e.confidence_threshold > 0 and self._probs[self._object] >= e.confidence_threshold
        )
        truncated = self._steps >= e.steps_per_episode
        self._last_reward = reward  # shown in render()'s caption
        info = self._get_info()
        info["reward_terms"] = terms
        info["action_clipped"] = self._clipped
        return self._get_obs(), reward, bool(terminated), bool(truncated), info

    def _expect(self, phase: str) -> None:
        if self._pending != phase:
            raise RuntimeError(f"end_{phase}() must follow begin_{phase}()")
        self._pending = ""

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """``render_mode="rgb_array"``: a ``render_size`` frame of the camera's whole field
        (arm and object, whatever ``scene.camera.view``), with the classifier's view as an inset
        (top left), its probabilities as bars along the bottom (the predicted class dark, the
        true one green; with each class's short name and its % from 160 px), a caption (step,
        reward, the view's and the fused decision, the true class, whether it was a new view)
        and a refused step marked by a red border. ``render_mode=None``: nothing (None), as
        gymnasium has it."""
        if self.render_mode is None or self._view is None:
            return None
        from nbv.env.frame import compose_frame

        scene = self.scene.camera.render_field(self.render_size)
        names = self.scene.object_set.names
        predicted = int(np.argmax(self._probs))
        fused = int(np.argmax(self._fused))
        caption = "\n".join(
            [
                f"step {self._steps}/{self.cfg.env.steps_per_episode}"
                + (f"  reward {self._last_reward:+.2f}" if self._steps else "  (start view)"),
                f"view: {names[predicted]} {self._probs[predicted]:.2f}",
                f"fused: {names[fused]} {self._fused[fused]:.2f}",
                f"true: {names[self._object]}",
                "new view" if self._new_view else "no new view",
            ]
        )
        refused = self._steps > 0 and not self._moved(self._view.pose)
        return compose_frame(
            scene, self._view.image, self._probs, self._object, names, caption, refused
        )

    def close(self) -> None:
        self.scene.close()
