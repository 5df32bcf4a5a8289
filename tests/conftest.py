"""Shared fixtures: a fake classifier with the real interface, and a tiny trained run."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest


class FakeClassifier:
    """Probabilities that depend on the image (so poses matter), deterministic, instant."""

    def __init__(self, n_classes: int) -> None:
        self.n_classes = n_classes
        self.weights = np.random.default_rng(0).normal(size=(3, n_classes))

    def predict_proba(self, images_uint8_nhwc: np.ndarray) -> np.ndarray:
        x = np.asarray(images_uint8_nhwc, dtype=np.float64)
        feats = 1.0 - x.mean(axis=(1, 2)) / 255.0  # darker = more object
        logits = 20.0 * feats @ self.weights
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)


@pytest.fixture
def fake_classifier() -> FakeClassifier:
    return FakeClassifier(3)


def tiny_copy(
    tiny_run: Path,
    folder: Path,
    sets: Sequence[str] = (),
    parts: Sequence[str] = ("images", "classifiers"),
) -> tuple[Path, Any]:
    """A new tiny run folder with ``sets`` on top of the preset, holding the tiny run's
    ``parts`` (its image sets and classifiers): for tests that change only what comes after."""
    import shutil

    from nbv.run import open_run

    run, cfg = open_run(folder, "tiny", list(sets))
    for sub in parts:
        shutil.copytree(tiny_run / sub, run / sub)
    return run, cfg


def parser_leaves(p: argparse.ArgumentParser, path: tuple[str, ...] = ()):  # type: ignore[no-untyped-def]
    """Every command of ``nbv``'s parser: (its words, its parser)."""
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(path), p
        return
    for name, sub in subs[0].choices.items():
        yield from parser_leaves(sub, (*path, name))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with the tiny preset's image sets and M(S_objects) trained (a few seconds)."""
    from nbv.run import open_run
    from nbv.stages.classifiers import train_model
    from nbv.stages.images import generate_dataset

    run, cfg = open_run(tmp_path_factory.mktemp("runs") / "tiny", "tiny")
    generate_dataset(cfg, run)
    train_model(cfg, run, "objects")
    return run


def policy_headline(**values: object) -> dict[str, object]:
    """A policy's summary headline (``results.PolicyHeadline`` fields) for hand-made summaries:
    neutral values, with ``values`` on top."""
    final = values.get("accuracy_fused", 0.5)
    base: dict[str, object] = {
        "description": "a test policy",
        "knows": {
            "label_in_observation": False,
            "label_in_choice": False,
            "simulator_look_ahead": False,
        },
        "deployable": True,
        "new_views_per_episode": 1.0,
        "refused_actions": 0.0,
        "out_of_view_actions": 0.0,
        "renders_per_episode": 1.0,
        "classifier_calls_per_episode": 1.0,
        "accuracy_start_view": final,
        "accuracy_best_pose_oracle": final,
        "cdiff": {"start": 0.0, "first": 0.0, "best": 0.0},
        "conf_true": {"start": 0.0, "first": 0.0, "best": 0.0},
        "accuracy_most_confident": final,
        "accuracy_fused": final,
        "accuracy_fused_ci95": [None, None],
    }
    return {**base, **values}


def fake_evaluation(
    run, curves: dict[str, list[float]], extra: dict[str, dict] | None = None
) -> None:
    """An evaluation folder of agent ``a5`` with the given fused-accuracy curves per policy
    (``extra``: more of a policy's metrics.json)."""
    from nbv.io import atomic_write_json
    from nbv.run import RunLayout

    files = RunLayout(run).evaluation("a5")
    for policy, curve in curves.items():
        metrics = {"accuracy_vs_actions": {"fused": curve}, **(extra or {}).get(policy, {})}
        atomic_write_json(files.metrics(policy), metrics)
    eval_summary(
        {p: policy_headline(accuracy_fused_vs_actions=c) for p, c in curves.items()},
        steps=len(next(iter(curves.values()))) - 1,
    ).to_json(files.summary)


def eval_summary(policies: dict[str, dict], steps: int, **fields: Any) -> Any:
    """A hand-made robot-mode ``results.EvalSummary`` of agent ``a5`` (``fields`` on top) with
    these policies' headlines (:func:`policy_headline`)."""
    from nbv.results import EvalSummary

    base: dict[str, Any] = {
        "agent": "a5",
        "preset": "tiny",
        "mode": "robot",
        "classifier": "robot_pre",
        "observation": "deployable",
        "episodes_per_object": 1,
        "greedy_candidates": 2,
        "agent_minus_policy_fused": {},
    }
    return EvalSummary(**{**base, **fields}, steps=steps, policies=policies)
