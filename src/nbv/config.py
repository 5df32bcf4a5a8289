"""Configuration: one frozen dataclass per stage, composed into :class:`ExperimentConfig`.

YAML presets (``src/nbv/presets/*.yaml``, also reachable as ``configs/``) and ``--set key=value``
overrides map onto the same fields. Every key and value is checked before any work starts;
a bad one raises :class:`~nbv.errors.ConfigError` with one line naming the key, the value and what
is allowed. A preset may start with ``extends: OTHER`` to inherit another preset.

Units are in the field names (``_m`` metres, ``_deg`` degrees, ``_px`` pixels).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from nbv import paper
from nbv.errors import ConfigError
from nbv.policies.registry import policy_names

PRESET_DIR = Path(__file__).parent / "presets"


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None) -> Any:
    """A dataclass field with a docstring and an optional inclusive numeric range."""
    meta = {"doc": doc, "lo": lo, "hi": hi}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata=meta)


def _sub(cls: type) -> Any:
    return field(default_factory=cls, metadata={"doc": cls.__doc__ or ""})


# --------------------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class ObjectsConfig:
    """Which objects the scene can hold."""

    set: str = _f(
        "objects",
        "objects | distractors | complete | a folder with one mesh file (STL/OBJ) per class",
    )
    count: int = _f(0, "use only the first N classes of the set (0 = all)", lo=0)
    frame: Literal["original", "common"] = _f(
        "original",
        "original = the TEOS mesh files' own frames (vertex-mean centred, files 1-5 rotated "
        "180 deg about x), as the paper's images were made; common = one frame for all shapes",
    )
    mesh_scale: float = _f(1.0, "metres per mesh unit for a user mesh folder", lo=1e-9)
    colour_rgba: tuple[float, float, float, float] = _f(
        (0.8, 0.8, 0.8, 1.0), "object colour (light grey like the originals)"
    )


@dataclass(frozen=True)
class ArmConfig:
    """The arm that holds the object (robot mode)."""

    model: str = _f(
        "j2s7s300",
        "j2s7s300 (generated Kinova Gen2 primitive model) | kuka_iiwa | franka_panda | path to a URDF",
    )
    ee_link: str = _f("", "end-effector link name for a URDF by path (known models: automatic)")
    ik_outer_iterations: int = _f(10, "outer IK loop: solve, set joints, measure, repeat", lo=1)
    ik_inner_iterations: int = _f(100, "PyBullet IK iterations per solve", lo=1)
    ik_residual_m: float = _f(1e-5, "PyBullet IK residual threshold", lo=0.0)
    ik_restarts: int = _f(
        3,
        "random restarts after the current and home configurations miss (image sets, scene "
        "commands; env steps use env.step_ik_restarts, start poses none: another pose is drawn)",
        lo=0,
    )
    position_tolerance_m: float = _f(1e-3, "a pose counts as reached within this", lo=0.0)
    orientation_tolerance_deg: float = _f(0.5, "a pose counts as reached within this", lo=0.0)


@dataclass(frozen=True)
class CameraConfig:
    """Static pinhole camera (default = the released implementation's)."""

    eye_m: tuple[float, float, float] = _f((0.0, 0.27, 0.55), "camera position (world, m)")
    direction: tuple[float, float, float] = _f((1.0, 0.0, 0.0), "viewing direction (world)")
    up: tuple[float, float, float] = _f((0.0, 0.0, 1.0), "up vector (world)")
    fov_deg: float = _f(54.43, "vertical field of view", lo=1.0, hi=170.0)
    focal_px: float = _f(0.0, "focal length in pixels at size_px; overrides fov_deg if > 0", lo=0.0)
    size_px: int = _f(
        224, "square image size rendered (directly at the classifier's size)", lo=8, hi=2048
    )
    near_m: float = _f(0.01, "near clipping plane", lo=1e-4)
    far_m: float = _f(2.0, "far clipping plane", lo=1e-3)
    view: Literal["full", "hand"] = _f(
        "full",
        "full = the camera's whole frame (the paper's); hand = only a square window of side "
        "window_m around the held object's frame (where the arm's forward kinematics puts it), "
        "rendered directly at size_px: the same camera, a narrower off-centre projection",
    )
    window_m: float = _f(
        0.25,
        "hand view: side of the square window at the held object's depth (m); the default fits "
        "every TEOS shape in every orientation in the default action box (docs/SCENE.md)",
        lo=0.01,
        hi=5.0,
    )

    @property
    def window_used_m(self) -> float | None:
        """The hand window's side (m), or None in the full view (no window is used)."""
        return self.window_m if self.view == "hand" else None


def view_words(view: str, window_m: float | None) -> str:
    """How outputs name a camera view (from a config or from a file that recorded it)."""
    return f"hand view ({window_m:g} m window)" if view == "hand" else "full frame"


@dataclass(frozen=True)
class SceneConfig:
    """The PyBullet scene: arm, held object, camera."""

    mode: Literal["robot", "objects"] = _f(
        "robot", "robot = the arm holds the object; objects = the object alone at the pose"
    )
    objects: ObjectsConfig = _sub(ObjectsConfig)
    arm: ArmConfig = _sub(ArmConfig)
    camera: CameraConfig = _sub(CameraConfig)
    box_min_m: tuple[float, float, float] = _f(
        (0.4, -0.05, -0.05), "action box lower corner, relative to the camera eye (m)"
    )
    box_max_m: tuple[float, float, float] = _f(
        (0.8, 0.05, 0.05), "action box upper corner, relative to the camera eye (m)"
    )
    rotation_sampler: Literal["uniform", "paper"] = _f(
        "uniform",
        "uniform = uniform over rotations; paper = U(-1,1)^4 normalised (the original, not uniform)",
    )


# ------------------------------------------------------------------------------ data, classifier


@dataclass(frozen=True)
class DatasetConfig:
    """The image sets S_objects and S_robot."""

    poses: int = _f(
        paper.POSES_PER_CLASS,
        "random poses per class (the same poses for every class and both sets)",
        lo=10,
        hi=1_000_000,
    )
    split: tuple[float, float, float] = _f((0.8, 0.1, 0.1), "train/val/test fractions per class")
    sets: tuple[str, ...] = _f(("objects", "robot"), "which sets to generate: objects, robot")
    workers: int = _f(2, "worker processes (one PyBullet client each)", lo=1)
    chunk_size: int = _f(256, "images per chunk file", lo=1)
    min_visible_fraction: float = _f(
        0.0,
        "resample a robot-mode pose when less of the object is visible than this",
        lo=0.0,
        hi=1.0,
    )
    max_resample: int = _f(50, "attempts per pose before giving up", lo=1)


@dataclass(frozen=True)
class ClassifierConfig:
    """BasicNet and its training recipe (defaults: the released code's, ``nbv.paper.CLASSIFIER``)."""

    head: Literal["paper", "code"] = _f(
        "paper",
        "paper = global average pool + Linear(128 -> n); code = the released 6272-feature head",
    )
    width: float = _f(1.0, "channel multiplier (1.0 = the paper's 32/64/128/128)", lo=0.05, hi=4.0)
    epochs: int = _f(paper.CLASSIFIER.epochs, "maximum epochs", lo=1)
    batch_size: int = _f(paper.CLASSIFIER.batch_size, "training batch size", lo=1)
    lr: float = _f(paper.CLASSIFIER.lr, "Adam learning rate", lo=0.0)
    weight_decay: float = _f(paper.CLASSIFIER.weight_decay, "Adam weight decay", lo=0.0)
    lr_step_epochs: int = _f(
        paper.CLASSIFIER.lr_step_epochs,
        "divide the learning rate by lr_gamma every this many epochs",
        lo=1,
    )
    lr_gamma: float = _f(
        paper.CLASSIFIER.lr_gamma, "learning-rate factor at each step", lo=0.0, hi=1.0
    )
    rotation_deg: float = _f(
        paper.CLASSIFIER.rotation_deg,
        "random rotation augmentation (+- degrees)",
        lo=0.0,
        hi=180.0,
    )
    hflip: bool = _f(
        False,
        "random horizontal flip (off: a flip turns an object into its mirror image, and several "
        "TEOS distractors are mirror images of objects)",
    )
    patience: int = _f(
        0, "early stopping after this many epochs without improvement (0 = off)", lo=0
    )
    finetune_epochs: int = _f(0, "epochs for M_pre (0 = same as epochs)", lo=0)
    finetune_lr: float = _f(0.0, "Adam learning rate for M_pre (0 = same as lr)", lo=0.0)
    finetune_lr_step_epochs: int = _f(
        0, "M_pre's learning-rate step, in epochs (0 = same as lr_step_epochs)", lo=0
    )
    bf16: bool = _f(True, "bf16 autocast where the device supports it (training and inference)")
    inference: Literal["reference", "fp32", "bf16", "auto"] = _f(
        "fp32",
        "inference path of the env and evaluation: fp32 = BN folded + channels_last as a frozen "
        "TorchScript graph (arg-max identical to float32 on the test sets); bf16 is faster where "
        "the CPU has it but agreed with float32 too rarely (docs/PERFORMANCE.md)",
    )
    device: str = _f("auto", "auto | cpu | cuda | cuda:N")
    threads: int = _f(
        1,
        "torch CPU threads (0 = all cores). 1 by default: with 2 threads on a 2-core machine a "
        "train step became many times slower whenever the other core was busy "
        "(docs/PERFORMANCE.md)",
        lo=0,
    )


# ------------------------------------------------------------------------------ env, agent, eval


@dataclass(frozen=True)
class EnvConfig:
    """The next-best-view environment (paper Sec. III)."""

    classifier: Literal["objects", "robot", "robot_pre"] = _f(
        "objects",
        "which trained classifier gives the reward: M(S_objects), M(S_robot), M_pre(S_robot)",
    )
    steps_per_episode: int = _f(10, "episode length (paper: 100 or 10)", lo=1)
    observation: Literal["paper", "paper_code", "deployable"] = _f(
        "paper",
        "paper = pose + confidence difference (needs the label); paper_code = + true object id; "
        "deployable = pose + class probabilities (no ground truth)",
    )
    fuse_probabilities: bool = _f(False, "deployable: observe probabilities fused over the episode")
    step_features: bool = _f(
        False,
        "add to the observation what the last step did: 1 if the arm did not reach the "
        "commanded pose (refused, or missed with unreachable=closest), that commanded pose, and "
        "the fraction of the episode left (a time feature); off = the paper's observation",
    )
    view_memory: bool = _f(
        False,
        "add to the observation which parts of the view sphere the episode's fused views cover: "
        "14 cells (the directions of a cube's faces and corners in the object's frame), 1 where "
        "a fused view looked at the object from nearest that direction (no ground truth); off = "
        "the paper's observation",
    )
    unreachable: Literal["refuse", "closest"] = _f(
        "refuse",
        "a pose the arm cannot reach: refuse = the arm stays, the view is unchanged and the "
        "reward is unreachable_penalty; closest = the arm goes to the closest pose its IK "
        "reaches (the released code) and the view there counts, the miss is in info",
    )
    reward: Literal["cdiff", "fused_gain"] = _f(
        "cdiff",
        "cdiff = the paper's reward_scale x C_diff of the new view; fused_gain = reward_scale x "
        "the change of C_diff of the probabilities fused over the episode's new views (what "
        "the view adds to a deployable decision). Both use the label in simulation only",
    )
    action_mode: Literal["absolute", "delta"] = _f("absolute", "absolute target pose or a delta")
    delta_position_m: float = _f(0.05, "delta mode: largest position change per step", lo=0.0)
    delta_rotation_deg: float = _f(45.0, "delta mode: largest rotation per step", lo=0.0)
    reward_scale: float = _f(10.0, "reward = scale * confidence difference (code: 10)")
    first_step_reward: Literal["zero", "cdiff"] = _f(
        "zero", "zero = the released code's 0 on an episode's first step"
    )
    out_of_view_penalty: float = _f(-10.0, "reward when the object is not fully in view")
    unreachable_penalty: float = _f(-10.0, "reward when the arm cannot reach the pose")
    object_order: Literal["ascending", "descending", "random"] = _f(
        "ascending", "which object each new episode holds"
    )
    confidence_threshold: float = _f(
        0.0,
        "end the episode (terminated) when the true-class confidence exceeds this (0 = off)",
        lo=0.0,
        hi=1.0,
    )
    visible_fraction: bool = _f(
        False,
        "report info['visible_fraction'] each step (a second render and two segmentation masks; "
        "cost in docs/PERFORMANCE.md); off: the key is not in info",
    )
    new_view_min_rotation_deg: float = _f(
        15.0,
        "a view counts as new (fused, and paid by fused_gain) only if its orientation differs "
        "by at least this from that of every view fused before in the episode, or its position "
        "by new_view_min_position_m; chosen from how fast the classifier's output decorrelates "
        "with the angle (docs/ENV.md); -1 = twice the arm's IK tolerances (versions before it)",
        lo=-1.0,
    )
    new_view_min_position_m: float = _f(
        0.2,
        "... or whose position differs by at least this (m) from every fused view's; -1 = twice "
        "the arm's IK tolerances (versions before it)",
        lo=-1.0,
    )
    step_ik_restarts: int = _f(
        0,
        "random IK restarts for a step's pose before it is refused as unreachable; each costs "
        "an IK solve on a pose the arm cannot reach and they rescue few reachable poses "
        "(docs/ENV.md)",
        lo=0,
    )


@dataclass(frozen=True)
class AgentConfig:
    """Soft Actor-Critic (stable-baselines3, or SBX: ``backend``) with the paper's settings as
    defaults."""

    total_steps: int = _f(paper.SAC.total_steps, "environment steps", lo=1, hi=1_000_000_000)
    batch_size: int = _f(paper.SAC.batch_size, "SAC batch size", lo=1)
    tau: float = _f(paper.SAC.tau, "target smoothing", lo=0.0, hi=1.0)
    gamma: float = _f(paper.SAC.gamma, "discount", lo=0.0, hi=1.0)
    lr: float = _f(paper.SAC.lr, "learning rate", lo=0.0)
    buffer_size: int = _f(paper.SAC.buffer_size, "replay buffer size", lo=1, hi=10_000_000)
    learning_starts: int = _f(
        -1,
        f"steps before learning (-1 = {paper.SAC.learning_starts_per_class} x number of classes)",
        lo=-1,
    )
    train_freq: int = _f(paper.SAC.train_freq, "update every N steps", lo=1)
    gradient_steps: int = _f(
        paper.SAC.gradient_steps,
        "gradient steps per env step (with n_envs = N, N x this per update call, so the "
        "updates per transition stay the paper's)",
        lo=1,
    )
    target_update_interval: int = _f(
        paper.SAC.target_update_interval, "target network update interval", lo=1
    )
    ent_coef: str = _f("auto", "entropy coefficient: auto | a number")
    target_entropy: str = _f("auto", "target entropy: auto | a number")
    net_arch: tuple[int, ...] = _f(paper.SAC.net_arch, "MLP hidden sizes")
    n_envs: int = _f(1, "parallel environments (subprocesses when > 1)", lo=1)
    vec_env: Literal["auto", "subprocess", "batched"] = _f(
        "auto",
        "with n_envs > 1: subprocess = each worker classifies its own views (faster on a CPU); "
        "batched = workers render, one batched forward here (for a GPU); auto = batched when "
        "the classifier runs on CUDA",
    )
    overlap: bool = _f(
        False,
        "step the env(s) in worker processes while this process makes the previous step's "
        "gradient update (the next action then comes from the policy one update older); "
        "faster on 2+ cores (docs/PERFORMANCE.md)",
    )
    backend: Literal["sb3", "sbx"] = _f(
        "sb3",
        "the SAC implementation: sb3 = stable-baselines3 (PyTorch); sbx = SBX (JAX, the same "
        'algorithm and settings, its update one compiled call; pip install -e ".[sbx]"; '
        "docs/PERFORMANCE.md)",
    )
    algorithm: Literal["sac", "tqc", "crossq"] = _f(
        "sac",
        "sac = Soft Actor-Critic (the paper's); tqc = Truncated Quantile Critics (SAC with "
        "distributional critics, the top quantiles dropped); crossq = CrossQ (SAC without target "
        "networks, batch-normalised critics, an actor update every 3rd step): each with its "
        "library's own defaults beside these settings (tqc and crossq with agent.backend=sb3 come "
        'from sb3-contrib: pip install -e ".[contrib]")',
    )
    init_from: str = _f("", "start from this agent's best weights (agent5: agent4)")
    finetune_steps: int = _f(
        0,
        "environment steps of an agent that starts from another's weights (init_from: agent5); "
        "0 = total_steps (total_steps then counts for the agents that start from scratch)",
        lo=0,
        hi=1_000_000_000,
    )
    init_ent_coef: Literal["reset", "keep"] = _f(
        "reset",
        "with init_from, the entropy coefficient: reset = start again at its initial value "
        "(what SB3's set_parameters does; the optimisers' states are taken either way); keep = "
        "the starting agent's learnt value",
    )
    val_every_steps: int = _f(paper.SAC.val_every_steps, "validation interval (steps)", lo=1)
    val_episodes_per_object: int = _f(
        paper.SAC.val_episodes_per_object, "validation episodes per object", lo=1, hi=10_000
    )
    val_steps: int = _f(paper.SAC.val_steps, "deterministic steps per validation episode", lo=1)
    select_by: Literal["auto", "cdiff", "fused_cdiff"] = _f(
        "auto",
        "the validation number that picks best_model.zip: cdiff = the paper's mean C_diff of an "
        "episode's views; fused_cdiff = C_diff of the probabilities fused over the episode, "
        "after its last step (the deployable decision); auto = fused_cdiff with "
        "env.reward=fused_gain, else cdiff",
    )
    checkpoint_every_steps: int = _f(
        paper.SAC.val_every_steps,
        "checkpoint (with replay buffer) interval (default: the validation interval)",
        lo=1,
    )
    device: str = _f("auto", "auto | cpu | cuda")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of policies and baselines on the same saved start poses."""

    episodes_per_object: int = _f(
        paper.EVAL_EPISODES_PER_OBJECT, "random start poses per object", lo=1, hi=100_000
    )
    steps: int = _f(10, "actions per episode", lo=1)
    policies: tuple[str, ...] = _f(
        policy_names(), "policies and baselines (nbv.policies; `nbv policies` lists them)"
    )
    greedy_candidates: int = _f(8, "greedy look-ahead / oracle: candidate poses per step (K)", lo=1)
    reach_tries: int = _f(
        20,
        "random, sweep, fixed_tour (robot mode): poses checked with the arm's IK (no render, no "
        "classifier) before one is commanded; when none is reachable the arm stays",
        lo=1,
    )
    tour_candidates: int = _f(
        24,
        "fixed_tour: the library of view changes (rotations of the start pose) its tour is "
        "chosen from, on the validation starts",
        lo=1,
    )


@dataclass(frozen=True)
class ReproduceConfig:
    """What `nbv reproduce` runs."""

    agents: tuple[str, ...] = _f(
        ("agent4", "agent5", "agent4-deployable", "agent5-deployable"),
        "agents to train and evaluate, in this order: a paper agent preset (agent1..agent5), "
        "optionally with -<observation> (agent4-deployable: the label-free variant)",
    )


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: every stage's settings."""

    name: str = _f("nbv", "experiment name")
    seed: int = _f(0, "the one seed every random stream is derived from", lo=0)
    scene: SceneConfig = _sub(SceneConfig)
    dataset: DatasetConfig = _sub(DatasetConfig)
    classifier: ClassifierConfig = _sub(ClassifierConfig)
    env: EnvConfig = _sub(EnvConfig)
    agent: AgentConfig = _sub(AgentConfig)
    eval: EvalConfig = _sub(EvalConfig)
    reproduce: ReproduceConfig = _sub(ReproduceConfig)


# ------------------------------------------------------------------------------ building


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(str(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} numbers" if args else "a list"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in the field's own type."""
    origin = get_origin(tp)
    bad = ConfigError(f"{key}: invalid value {value!r} (allowed: {_type_name(tp)})")
    if origin is Literal:
        if value not in get_args(tp):
            raise bad
        return value
    if origin in (Union, types.UnionType):
        for arg in get_args(tp):
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                continue
        raise bad
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise bad
        return tuple(_coerce(v, a, key) for v, a in zip(value, args, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if tp is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # YAML reads `ent_coef: 0.1` as a number
        if not isinstance(value, str):
            raise bad
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")


def from_dict(cls: type, data: dict[str, Any] | None, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a nested dict, rejecting unknown keys and bad values."""
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{prefix}{unknown[0]}"
        raise ConfigError(f"unknown key '{key}' (allowed: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        key = f"{prefix}{name}"
        tp = hints[name]
        value = data[name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a mapping of settings, got {value!r}")
            kwargs[name] = from_dict(tp, value, f"{key}.")  # type: ignore[arg-type]
            continue
        value = _coerce(value, tp, key)
        lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
        for v in value if isinstance(value, tuple) else (value,):
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            if number and (
                not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi)
            ):
                rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
                raise ConfigError(
                    f"{key}: invalid value {value!r} (allowed: a finite number in {rng})"
                )
        kwargs[name] = value
    return cls(**kwargs)


#: Keys added after run folders were first written, each with the value that is the behaviour
#: of the versions before it (None: its default is; a function: of the stored config), so a
#: stored config without it is complete and means what it meant (:func:`with_added_keys`).
ADDED_KEYS: dict[str, Any] = {
    "scene.camera.view": None,
    "scene.camera.window_m": None,
    "env.step_features": None,
    "env.unreachable": None,
    "env.view_memory": None,
    "env.reward": None,
    "agent.overlap": None,
    "agent.backend": None,
    "agent.algorithm": None,
    "agent.finetune_steps": None,
    # before it, SB3's agents started the coefficient again and SBX's kept it
    "agent.init_ent_coef": lambda data: (
        "keep" if (data.get("agent") or {}).get("backend") == "sbx" else "reset"
    ),
    "agent.select_by": "cdiff",  # before it, every agent was picked by the per-view C_diff
    "classifier.finetune_lr": None,
    "classifier.finetune_lr_step_epochs": None,
    # before them a new view was any pose twice the IK tolerances from every fused view
    "env.new_view_min_rotation_deg": -1.0,
    "env.new_view_min_position_m": -1.0,
    "eval.reach_tries": None,
    "eval.tour_candidates": None,
}


def with_added_keys(data: dict[str, Any]) -> dict[str, Any]:
    """A stored config (nested dict) with each key of :data:`ADDED_KEYS` it lacks set to the
    value its version meant."""
    out = copy.deepcopy(data)
    for key, before in ADDED_KEYS.items():
        if callable(before):  # the value its version meant depends on the rest of the config
            before = before(data)
        if before is None:
            continue
        *parents, leaf = key.split(".")
        node: Any = out
        for name in parents:
            node = node.get(name) if isinstance(node, dict) else None
        if isinstance(node, dict):  # a lost section is missing_key's to report
            node.setdefault(leaf, before)
    return out


def missing_key(cls: type, data: Any, prefix: str = "") -> str | None:
    """The first key of ``cls`` that ``data`` lacks (None: complete), keys of :data:`ADDED_KEYS`
    apart. A stored config must be complete: a file cut short would otherwise get defaults (the
    paper's scale) for what it lost."""
    if not isinstance(data, dict):
        return prefix[:-1] or "config"
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f"{prefix}{f.name}" in ADDED_KEYS:
                continue
            return f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            sub = missing_key(hints[f.name], data[f.name], f"{prefix}{f.name}.")  # type: ignore[arg-type]
            if sub:
                return sub
    return None


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists) for YAML."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.safe_load`` that refuses a key written twice in one mapping (PyYAML would keep the
    last one silently, so an edited config could run with another value than the one read)."""


class DuplicateKeyError(yaml.constructor.ConstructorError):
    """A key written twice in one YAML mapping."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        try:
            twice = key in seen
        except TypeError:  # an unhashable key: construct_mapping reports it, as safe_load does
            continue
        if twice:
            raise DuplicateKeyError(None, None, f"key {key!r} is given twice", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def yaml_error(exc: Exception) -> str:
    """A YAML parser's error in one line: where, and what (PyYAML's own text is 4-6 lines with
    a snippet of the file)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{problem}"


def load_yaml(text: str) -> Any:
    """Parse YAML as ``yaml.safe_load`` does, but a key given twice in a mapping is an error."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r}: cannot read ({exc.strerror})") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(
            f"config file {str(path)!r}: not valid YAML ({yaml_error(exc)})"
        ) from None
    if data is None:  # an empty file is a mistake, not "the paper's defaults"
        raise ConfigError(
            f"config file {str(path)!r}: is empty (write at least `name: ...`, or `extends: paper`)"
        )
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r}: expected a mapping at the top level")
    return data


def _resolve_source(source: str) -> Path:
    """A preset name is a preset (a run folder ``./quick`` does not shadow it); anything else is a
    path only if it is a file, or ends in .yaml / .yml."""
    path = Path(source)
    preset = PRESET_DIR / f"{source}.yaml"
    if path.suffix in (".yaml", ".yml") or (path.is_file() and not preset.is_file()):
        if not path.is_file():
            raise ConfigError(f"config file {source!r}: no such file")
        return path
    if source in preset_names():
        return preset
    raise ConfigError(
        f"config {source!r}: neither a YAML file nor a preset (presets: {', '.join(preset_names())})"
    )


def load_raw(source: str, _seen: tuple[str, ...] = ()) -> dict[str, Any]:
    """Read a preset name or YAML file into a nested dict, following ``extends``."""
    path = _resolve_source(source)
    if str(path.resolve()) in _seen:
        raise ConfigError(f"config {source!r}: 'extends' forms a cycle")
    data = _read_yaml(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends: invalid value {parent!r} (allowed: a preset or file)")
    if not Path(parent).is_absolute() and (path.parent / parent).is_file():
        parent = str(path.parent / parent)
    return deep_merge(load_raw(parent, (*_seen, str(path.resolve()))), data)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``'a.b.c=value'`` -> (['a','b','c'], value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = load_yaml(raw) if raw.strip() else ""
    except DuplicateKeyError as exc:
        raise ConfigError(f"--set {text!r}: {exc.problem}") from None
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: typing.Iterable[str]) -> dict[str, Any]:
    out = dict(data)
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for part in parts[:-1]:
            child = node.get(part)
            child = dict(child) if isinstance(child, dict) else {}
            node[part] = child
            node = child
        node[parts[-1]] = value
    return out


def load_config(
    source: str | None = "quick", overrides: typing.Iterable[str] = ()
) -> ExperimentConfig:
    """Load a preset or YAML file, apply ``key.path=value`` overrides, and validate everything."""
    data = load_raw(source) if source else {}
    data = apply_overrides(data, overrides)
    cfg = from_dict(ExperimentConfig, data)
    validate(cfg)
    return cfg


def load_stored(path: Path, overrides: typing.Iterable[str] = ()) -> ExperimentConfig:
    """A config nbv wrote (an agent's ``config.yaml``), with the keys added since read as its
    version meant them (:func:`with_added_keys`); ``overrides`` on top."""
    data = apply_overrides(with_added_keys(_read_yaml(path)), overrides)
    cfg = from_dict(ExperimentConfig, data)
    validate(cfg)
    return cfg


def stored_config(data: Any, where: str, advice: str) -> ExperimentConfig:
    """A config nbv wrote (a run folder's config.yaml, a run digest's), as a nested dict: it
    must be complete (a file cut short would otherwise get defaults, the paper's scale, for what
    it lost), keys added since read as its version meant them (:func:`with_added_keys`), and
    valid; otherwise a one-line error naming ``where`` with ``advice``."""
    if not isinstance(data, dict):
        what = "empty" if data is None else "not the mapping nbv writes"
        raise ConfigError(f"{where}: damaged ({what}); {advice}")
    lost = missing_key(ExperimentConfig, data)
    if lost:
        raise ConfigError(
            f"{where}: damaged or incomplete (no {lost!r}; nbv writes every key); {advice}"
        )
    cfg = from_dict(ExperimentConfig, with_added_keys(data))
    validate(cfg)
    return cfg


def with_overrides(cfg: ExperimentConfig, *overrides: str) -> ExperimentConfig:
    """``cfg`` with ``key.path=value`` overrides applied, checked like a loaded config."""
    new = from_dict(ExperimentConfig, apply_overrides(to_dict(cfg), overrides))
    validate(new)
    return new


def validate(cfg: ExperimentConfig) -> None:
    """Checks that involve more than one field."""
    s, n = cfg.dataset.split, cfg.dataset.poses
    n_train, n_val = int(round(s[0] * n)), int(round(s[1] * n))  # as data.generate splits
    if abs(sum(s) - 1.0) > 1e-6 or min(s) < 0 or min(n_train, n_val, n - n_train - n_val) < 1:
        raise ConfigError(
            f"dataset.split: invalid value {list(s)} (allowed: 3 fractions summing to 1, each "
            f"giving at least one of the dataset.poses={cfg.dataset.poses} poses: train, "
            "validation and test all need images)"
        )
    for name in cfg.dataset.sets:
        if name not in ("objects", "robot"):
            raise ConfigError(f"dataset.sets: invalid value {name!r} (allowed: objects, robot)")
    lo, hi = cfg.scene.box_min_m, cfg.scene.box_max_m
    if any(a > b for a, b in zip(lo, hi, strict=True)):
        raise ConfigError(
            f"scene.box_min_m: {list(lo)} exceeds scene.box_max_m {list(hi)} on some axis"
        )
    if cfg.scene.camera.near_m >= cfg.scene.camera.far_m:
        raise ConfigError(
            f"scene.camera.near_m: {cfg.scene.camera.near_m} must be below far_m {cfg.scene.camera.far_m}"
        )
    _check_sac_number("ent_coef", cfg.agent.ent_coef, "auto | auto_<initial value> | a number > 0")
    if cfg.agent.init_ent_coef == "keep" and not cfg.agent.ent_coef.startswith("auto"):
        raise ConfigError(
            f"agent.init_ent_coef: invalid value 'keep' with agent.ent_coef={cfg.agent.ent_coef} "
            "(allowed: reset; keep takes a learnt coefficient, agent.ent_coef auto or auto_<x>)"
        )
    _check_sac_number("target_entropy", cfg.agent.target_entropy, "auto | a number")
    if not cfg.agent.net_arch or min(cfg.agent.net_arch) < 1:
        raise ConfigError(
            f"agent.net_arch: invalid value {list(cfg.agent.net_arch)} (allowed: positive sizes)"
        )
    dev = cfg.classifier.device
    if dev not in ("auto", "cpu", "cuda") and not dev.startswith("cuda:"):
        raise ConfigError(
            f"classifier.device: invalid value {dev!r} (allowed: auto | cpu | cuda | cuda:N)"
        )
    _check_reproduce_agents(cfg.reproduce.agents, cfg.env.observation)
    allowed = policy_names()  # the registry now (a user's policy registers on import)
    for name in cfg.eval.policies:
        if name not in allowed:
            raise ConfigError(
                f"eval.policies: invalid value {name!r} (allowed: {', '.join(allowed)})"
            )
    for key in ("new_view_min_rotation_deg", "new_view_min_position_m"):
        value = getattr(cfg.env, key)
        if value <= 0 and value != -1:  # 0 would make every view new, the same pose too
            raise ConfigError(
                f"env.{key}: invalid value {value!r} (allowed: > 0, or -1 for twice the arm's "
                "IK tolerances)"
            )
    if (cfg.env.new_view_min_rotation_deg == -1) != (cfg.env.new_view_min_position_m == -1):
        raise ConfigError(
            "env.new_view_min_rotation_deg / env.new_view_min_position_m: -1 (the rule before "
            "them) must be given to both or neither"
        )
    if cfg.agent.device not in ("auto", "cpu", "cuda"):
        raise ConfigError(
            f"agent.device: invalid value {cfg.agent.device!r} (allowed: auto | cpu | cuda)"
        )
    if cfg.agent.algorithm == "crossq":
        for key, default in (
            ("tau", paper.SAC.tau),
            ("target_update_interval", paper.SAC.target_update_interval),
        ):
            if getattr(cfg.agent, key) != default:
                raise ConfigError(
                    f"agent.{key}: invalid value {getattr(cfg.agent, key)} with "
                    f"agent.algorithm=crossq (CrossQ has no target networks; allowed: {default}, "
                    "which it does not use)"
                )
    if cfg.agent.backend == "sbx" and cfg.agent.target_update_interval != 1:
        raise ConfigError(
            f"agent.target_update_interval: invalid value {cfg.agent.target_update_interval} "
            "with agent.backend=sbx (SBX updates the targets every gradient step; allowed: 1)"
        )


def _check_sac_number(name: str, value: str, allowed: str) -> None:
    """SB3's entropy settings: ``auto``, ``auto_<float>`` (ent_coef only) or a finite float."""
    text = value
    if name == "ent_coef" and value.startswith("auto_"):
        text = value[len("auto_") :]
    elif value == "auto":
        return
    try:
        number = float(text)
    except ValueError:
        number = math.nan
    if not math.isfinite(number) or (name == "ent_coef" and number <= 0):
        raise ConfigError(f"agent.{name}: invalid value {value!r} (allowed: {allowed})")


def selection_metric(cfg: ExperimentConfig) -> str:
    """The validation number that picks an agent's best model (``agent.select_by``, resolved):
    what its reward pays for, unless set."""
    if cfg.agent.select_by != "auto":
        return cfg.agent.select_by
    return "fused_cdiff" if cfg.env.reward == "fused_gain" else "cdiff"


AGENT_PRESETS = ("agent1", "agent2", "agent3", "agent4", "agent5")
OBSERVATIONS = ("paper", "paper_code", "deployable")


def agent_folder_name(base: str, observation: str, run_observation: str) -> str:
    """The one naming rule of agents: ``agent4`` with the run's observation, ``agent4-deployable``
    (``<preset>-<observation>``) with another."""
    return base if not observation or observation == run_observation else f"{base}-{observation}"


def _check_reproduce_agents(agents: tuple[str, ...], run_observation: str) -> None:
    """Agent names (``agent4``, ``agent5-deployable``) and their order: an agent that starts from
    another (agent5 from agent4) must come after it."""
    allowed = "agent1..agent5, optionally -paper, -paper_code or -deployable"
    done: list[str] = []
    for name in agents:
        base, _, obs = name.partition("-")
        if base not in AGENT_PRESETS or (obs and obs not in OBSERVATIONS):
            raise ConfigError(f"reproduce.agents: invalid value {name!r} (allowed: {allowed})")
        init = load_raw(base).get("agent", {}).get("init_from", "")
        init_name = agent_folder_name(init, obs, run_observation)
        if init and init_name not in done:
            raise ConfigError(
                f"reproduce.agents: {name!r} starts from {init_name!r}, which must come before it"
            )
        done.append(agent_folder_name(base, obs, run_observation))


def save_config(cfg: ExperimentConfig, path: Path) -> None:
    from nbv.io import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))


def describe(cls: type = ExperimentConfig, prefix: str = "") -> list[str]:
    """One line per key with its default and doc (for `nbv config keys`)."""
    lines = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            lines.extend(describe(tp, f"{prefix}{f.name}."))  # type: ignore[arg-type]
        else:
            default = f.default
            lines.append(f"{prefix}{f.name} = {default!r}  # {f.metadata.get('doc', '')}")
    return lines
