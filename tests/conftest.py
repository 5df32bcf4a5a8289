"""Shared fixtures: a fake classifier with the real interface, and a tiny trained run."""

from __future__ import annotations

from pathlib import Path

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


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with the tiny preset's image sets and M(S_objects) trained (a few seconds)."""
    from nbv.run import open_run
    from nbv.study import generate_dataset, train_model

    run, cfg = open_run(tmp_path_factory.mktemp("runs") / "tiny", "tiny")
    generate_dataset(cfg, run)
    train_model(cfg, run, "objects")
    return run
