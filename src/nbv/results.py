"""The result of each stage as a typed record: what the stage function returns and the one JSON
file of the run folder it writes (``nbv/run.py`` owns where the file is, this module what is in
it). The study, the CLI, the report and the tools read these, never the raw JSON.

Each record checks its fields on ``load`` (:class:`nbv.io.JsonRecord`); a field with a default is
one that files written by earlier versions do not have.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from nbv.config import view_words
from nbv.errors import DataError
from nbv.io import JsonRecord, read_json
from nbv.paper import MODEL_LABELS

#: names that run folders made by earlier versions spell otherwise (old -> new); files are read
#: through :func:`renamed`, so an old run still evaluates and reports. ``c_diff`` became
#: ``cdiff`` on 2026-12-18, the spelling of the config values, the env's info and training.json.
RENAMED = {"c_diff": "cdiff"}

#: Policies of an evaluation made before issue 28's protocol, by their names now (their folders
#: under eval/<agent>/ keep the old names): ``random`` and ``sweep`` commanded poses blind.
PROTOCOL_1 = {"random": "random_blind", "sweep": "sweep_blind"}


def policy_folder(protocol: int, policy: str) -> str:
    """The folder under eval/<agent>/ of ``policy`` as an evaluation of ``protocol`` names it
    now: one of protocol 1 keeps its blind baselines under their old names."""
    if protocol < 2:
        return {v: k for k, v in PROTOCOL_1.items()}.get(policy, policy)
    return policy


def renamed(obj: Any) -> Any:
    """``obj`` (JSON data, or the column names of a CSV as a dict) with the keys of
    :data:`RENAMED` renamed, at every depth."""
    if isinstance(obj, dict):
        return {RENAMED.get(k, k): renamed(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [renamed(v) for v in obj]
    return obj


def load_policy_metrics(path: Path) -> dict[str, Any]:
    """``eval/<agent>/<policy>/metrics.json``: the paper's tables and every decision's accuracy
    for one policy (nested tables; the headline numbers are :class:`EvalSummary`'s)."""
    data = renamed(read_json(path, "evaluation metrics"))
    if not isinstance(data, dict):
        raise DataError(f"evaluation metrics {str(path)!r} is damaged; delete it and rerun")
    return data


@dataclass(frozen=True, kw_only=True)
class ImageSetManifest(JsonRecord):
    """``images/manifest.json``, written last by ``generate_image_sets``: what was made and how
    many poses had to be drawn again."""

    WHAT = "image-set manifest"

    class_names: list[str]
    sets: list[str]
    poses: int
    size_px: int
    view: str = "full"  # image sets made before the hand view have neither key
    window_m: float | None = None
    chunks: int
    poses_per_chunk: int
    seed: int
    split_fractions: list[float]
    #: poses drawn again: {"unreachable", "out_of_view", "occluded"}
    resampled: dict[str, int]
    seconds_this_call: float
    workers: int

    @property
    def images_per_set(self) -> int:
        return self.poses * len(self.class_names)


@dataclass(frozen=True, kw_only=True)
class ClassifierAccuracy(JsonRecord):
    """What ``evaluate_classifiers`` returns and writes to ``classifiers/accuracy.json``: per
    model and test set its accuracy (%), per-class accuracy, test-set size and the paper's
    number."""

    WHAT = "classifier accuracy"

    preset: str
    image_size_px: int
    view: str = "full"  # runs made before the hand view have neither key
    window_m: float | None = None
    width: float
    #: model -> test set -> {"accuracy", "per_class", "n_test", "paper"}
    models: dict[str, dict[str, dict[str, Any]]]
    #: model -> the SHA-256 of the best.pt the numbers are of (files before it: none)
    checkpoint_sha256: dict[str, str] = field(default_factory=dict)

    @classmethod
    def check(cls, data: dict[str, Any]) -> bool:
        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        models, hashes = data.get("models"), data.get("checkpoint_sha256", {})
        return (
            isinstance(models, dict)
            and all(m in MODEL_LABELS and isinstance(e, dict) for m, e in models.items())
            and all(
                s in ("objects", "robot")
                and isinstance(v, dict)
                and number(v.get("accuracy"))
                and number(v.get("paper"))
                for e in models.values()
                for s, v in e.items()
            )
            and isinstance(hashes, dict)
            and all(isinstance(h, str) for h in hashes.values())
        )

    def markdown(self) -> str:
        """``classifiers/accuracy.md``: the paper's Table I with ours beside it."""
        lines = [
            f"Classifier accuracy (%) on the test sets, preset `{self.preset}` "
            f"({self.image_size_px} px, {view_words(self.view, self.window_m)}, "
            f"width x{self.width}); "
            "paper (224 px, full frame, full width) in brackets.",
            "",
            "| model | object-only set (S_objects) | robot set (S_robot) |",
            "|---|---|---|",
        ]
        for model, entry in self.models.items():
            cells = []
            for s in ("objects", "robot"):
                e = entry.get(s)
                cells.append(f"{e['accuracy']:.2f} ({e['paper']:.2f})" if e else "-")
            lines.append(f"| {MODEL_LABELS[model]} | {cells[0]} | {cells[1]} |")
        return "\n".join(lines) + "\n"


#: ``agent.select_by`` -> the ``validation.csv`` column that picks the best model (each has
#: its per-object columns ``<select_by>_<k>``: ``cdiff_3``, ``fused_cdiff_3``)
SELECTION_COLUMN = {"cdiff": "mean_cdiff", "fused_cdiff": "fused_cdiff"}


@dataclass(frozen=True)
class TrainingSummary(JsonRecord):
    """What ``train`` returns and writes to ``training.json``."""

    WHAT = "agent training summary"

    agent: str
    steps: int
    seconds: float
    steps_per_second_this_call: float
    best_validation_mean_cdiff: float  # the best model's (the row select_by picked)
    final_validation_mean_cdiff: float
    observation: str
    mode: str
    classifier: str
    steps_per_episode: int
    n_envs: int
    vec_env: str
    # absent in older training.json files:
    overlap: bool = False  # agent.overlap
    backend: str = "sb3"  # agent.backend
    algorithm: str = "sac"  # agent.algorithm
    select_by: str = "cdiff"  # what picked best_model.zip (agent.select_by, resolved)
    best_validation_fused_cdiff: float | None = None  # the best model's, and the last row's,
    final_validation_fused_cdiff: float | None = None  # fused decision's C_diff
    validation_sha256: str | None = None  # validation.csv's at the end (checked by the report)


def _fits(cls: type, data: Any) -> bool:
    """Whether ``data`` is a dict with every field of dataclass ``cls`` that has no default and
    no other key."""
    fields = dataclasses.fields(cls)
    needed = {
        f.name
        for f in fields
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    return isinstance(data, dict) and needed <= set(data) <= {f.name for f in fields}


@dataclass(frozen=True, kw_only=True)
class PolicyHeadline:
    """One policy's headline numbers in an evaluation (``summary.json``'s ``policies``): what
    it is and knows, what it cost per episode, and its decisions' accuracy (%) after all
    actions; the full tables are its ``metrics.json``."""

    description: str
    knows: dict[str, bool]  # nbv.policies.Knowledge's fields
    deployable: bool
    new_views_per_episode: float
    refused_actions: float  # % of actions
    out_of_view_actions: float  # % of reached actions
    renders_per_episode: float
    classifier_calls_per_episode: float
    # absent in summaries before issue 28's protocol:
    ik_checks_per_episode: float = 0.0
    no_candidate_actions: float = 0.0
    accuracy_start_view: float
    accuracy_best_pose_oracle: float
    cdiff: dict[str, float]  # mean over objects: start, first, best, changes, steps to best
    conf_true: dict[str, float]  # the same for the true class's confidence
    accuracy_most_confident: float
    accuracy_fused: float
    accuracy_fused_ci95: list[float | None]  # None: no interval (one episode)
    #: after k = 0..T actions (absent before the curve was stored: the level after T only)
    accuracy_fused_vs_actions: list[float] | None = None

    #: the fields that are a policy's metrics.json values as they are
    FROM_METRICS: ClassVar[tuple[str, ...]] = (
        "description",
        "knows",
        "deployable",
        "new_views_per_episode",
        "refused_actions",
        "out_of_view_actions",
        "renders_per_episode",
        "classifier_calls_per_episode",
        "ik_checks_per_episode",
        "no_candidate_actions",
        "accuracy_start_view",
        "accuracy_best_pose_oracle",
    )

    @classmethod
    def from_metrics(cls, m: dict[str, Any]) -> PolicyHeadline:
        """The headline of a policy's ``metrics.json`` content."""
        av = m["accuracy_vs_actions"]
        return cls(
            **{
                **{k: m[k] for k in cls.FROM_METRICS},
                "cdiff": m["cdiff"]["mean"],
                "conf_true": m["conf_true"]["mean"],
                "accuracy_most_confident": av["most_confident"][-1],
                "accuracy_fused": av["fused"][-1],
                "accuracy_fused_ci95": m["accuracy_vs_actions_ci95"]["fused"][-1],
                "accuracy_fused_vs_actions": av["fused"],
            }
        )

    def fused_after(self, k: int, steps: int) -> float | None:
        """The fused accuracy after k actions (summaries before the curve: after all
        ``steps`` only)."""
        curve = self.accuracy_fused_vs_actions
        if curve is None:
            return self.accuracy_fused if k == steps else None
        return curve[k] if k < len(curve) else None


@dataclass(frozen=True)
class EvalSummary(JsonRecord):
    """What ``evaluate_agent`` returns and writes to ``eval/<agent>/summary.json``: the setting,
    each policy's headline numbers and the agent's paired differences to each baseline."""

    WHAT = "evaluation summary"

    @classmethod
    def upgrade(cls, data: Any) -> Any:
        data = renamed(data)
        if isinstance(data, dict) and "protocol" not in data and "strongest_baseline" in data:
            data["protocol"] = 2  # the first summaries of issue 28's protocol had no number
        if isinstance(data, dict) and "protocol" not in data:
            # written before issue 28's protocol: its random and sweep were the blind ones
            for key in ("policies", "agent_minus_policy_fused"):
                if isinstance(data.get(key), dict):
                    data[key] = {PROTOCOL_1.get(p, p): v for p, v in data[key].items()}
        return data

    agent: str
    preset: str
    mode: str
    classifier: str
    observation: str
    episodes_per_object: int
    steps: int
    greedy_candidates: int
    policies: dict[str, PolicyHeadline]
    agent_minus_policy_fused: dict[str, dict[str, Any]]
    #: baseline -> after k = 0..T actions, the agent's fused accuracy minus the baseline's,
    #: paired on the start poses ({"difference", "ci95"}); summaries before it have none
    agent_minus_policy_fused_by_k: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    #: the label-free baseline (deployable, not the agent) with the highest fused accuracy
    #: after all actions: the one the headline compares the agent with first
    strongest_baseline: str = ""
    #: the evaluation protocol (2: issue 28's, IK-checked baselines, new views by
    #: env.new_view_min_*; 1, summaries without the key: blind random and sweep, renamed to
    #: random_blind and sweep_blind when read)
    protocol: int = 1

    def __post_init__(self) -> None:  # as read from JSON: each policy's headline typed
        object.__setattr__(
            self,
            "policies",
            {
                p: h if isinstance(h, PolicyHeadline) else PolicyHeadline(**h)
                for p, h in self.policies.items()
            },
        )

    @classmethod
    def check(cls, data: dict[str, Any]) -> bool:
        policies = data.get("policies")
        return isinstance(policies, dict) and all(
            _fits(PolicyHeadline, h) for h in policies.values()
        )
