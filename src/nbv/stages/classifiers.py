"""The three classifiers (``classifiers/``): M(S_objects), M(S_robot) and M_pre(S_robot)
trained, then evaluated on both test sets (the paper's Table I)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nbv import paper
from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError
from nbv.io import atomic_write_text, file_sha256
from nbv.paper import MODEL_LABELS
from nbv.results import (
    ClassifierAccuracy,
)
from nbv.run import RunLayout
from nbv.seeding import derived_seed
from nbv.stages import StageClock, log

#: each model and the image set it trains on
MODEL_TRAIN_SET = {"objects": "objects", "robot": "robot", "robot_pre": "robot"}


def train_model(cfg: ExperimentConfig, run: Path, model: str) -> Any:
    """Train M(S_objects) (``objects``), M(S_robot) (``robot``) or M_pre(S_robot) (``robot_pre``)."""
    from nbv.classifier import train_classifier
    from nbv.data.generate import load_image_set

    if model not in MODEL_TRAIN_SET:
        raise ConfigError(
            f"--model: invalid value {model!r} (allowed: {', '.join(MODEL_TRAIN_SET)})"
        )
    data = load_image_set(run, MODEL_TRAIN_SET[model], cfg)
    init = None
    if model == "robot_pre":
        init = RunLayout(run).classifier("objects").best
        if not init.exists():
            raise DataError(
                f"M_pre(S_robot) is fine-tuned from M(S_objects), which is not trained in {str(run)!r}: "
                f"run `nbv classifier train --model objects --run {run}` first"
            )
    tr, va = data.indices("train"), data.indices("val")
    with StageClock(run, f"classifier_{model}") as clock:
        result = train_classifier(
            data.images.take(tr),
            data.labels[tr],
            data.images.take(va),
            data.labels[va],
            n_classes=len(data.class_names),
            cfg=cfg.classifier,
            out_dir=RunLayout(run).classifier(model).dir,
            seed=derived_seed(cfg.seed, "classifier", list(MODEL_TRAIN_SET).index(model)),
            init_checkpoint=init,
            log=lambda m: log(f"[{MODEL_LABELS[model]}] {m}"),
            class_names=data.class_names,
        )
        if result.epochs_this_call:  # a call that found the training done adds nothing
            clock.worked()
    return result


def evaluate_classifiers(cfg: ExperimentConfig, run: Path) -> ClassifierAccuracy:
    """Every trained model on both test sets: the paper's table, per-class accuracy, confusion
    matrices (PNG + CSV) and UMAP embeddings of the softmax outputs."""
    layout = RunLayout(run)
    hashes = {
        model: file_sha256(layout.classifier(model).best)
        for model in MODEL_TRAIN_SET
        if layout.classifier(model).best.exists()
    }
    done = _evaluated(layout, hashes)
    if done is not None:  # a resumed study: nothing to redo (no time is recorded)
        log(f"[classifiers] already evaluated ({', '.join(hashes)}): {layout.accuracy_json}")
        return done
    with StageClock(run, "classifier_evaluate") as clock:
        results = _evaluate_models(cfg, run, hashes)
        clock.worked()
    return results


def _evaluate_models(
    cfg: ExperimentConfig, run: Path, hashes: dict[str, str]
) -> ClassifierAccuracy:
    """:func:`evaluate_classifiers`' work: the models of ``hashes`` on both test sets."""
    from nbv.classifier import Predictor
    from nbv.classifier.metrics import accuracy, confusion_matrix, per_class_accuracy
    from nbv.data.generate import load_image_set
    from nbv.evaluate import plots

    layout = RunLayout(run)
    sets = {s: load_image_set(run, s, cfg) for s in ("objects", "robot") if s in cfg.dataset.sets}
    models: dict[str, dict[str, dict[str, Any]]] = {}
    for model in hashes:
        ckpt = layout.classifier(model).best
        predictor = Predictor.from_checkpoint(ckpt, device=cfg.classifier.device, inference="fp32")
        entry: dict[str, Any] = {}
        for set_name, data in sets.items():
            te = data.indices("test")
            probs = predictor.predict_proba(data.images.take(te)[:])
            y, pred = data.labels[te], probs.argmax(1)
            n = len(data.class_names)
            cm = confusion_matrix(y, pred, n)
            files = layout.classifier(model)
            np.savetxt(
                files.test_file(set_name, "confusion", "csv"),
                cm,
                delimiter=",",
                fmt="%.4f",
                header=",".join(data.class_names),
            )
            plots.confusion(
                cm,
                data.class_names,
                files.test_file(set_name, "confusion"),
                f"{MODEL_LABELS[model]} on the {set_name} test set ({cfg.name})",
            )
            plots.umap_embedding(
                probs,
                y,
                data.class_names,
                files.test_file(set_name, "umap"),
                f"UMAP of {MODEL_LABELS[model]} outputs, {set_name} test set",
                seed=cfg.seed,
            )
            entry[set_name] = {
                "accuracy": 100.0 * accuracy(y, pred),
                "per_class": dict(
                    zip(
                        data.class_names,
                        (100.0 * per_class_accuracy(y, pred, n)).tolist(),
                        strict=True,
                    )
                ),
                "n_test": int(len(y)),
                "paper": paper.ACCURACY[model][set_name],
            }
        models[model] = entry
    if not models:
        raise DataError(f"no trained classifier in {str(run)!r}: run `nbv classifier train` first")
    results = ClassifierAccuracy(
        preset=cfg.name,
        image_size_px=cfg.scene.camera.size_px,
        view=cfg.scene.camera.view,
        window_m=cfg.scene.camera.window_used_m,
        width=cfg.classifier.width,
        models=models,
        checkpoint_sha256=hashes,
    )
    results.to_json(layout.accuracy_json)
    atomic_write_text(layout.accuracy_md, results.markdown())
    return results


def _evaluated(layout: RunLayout, hashes: dict[str, str]) -> ClassifierAccuracy | None:
    """The stored evaluation if it is of exactly these checkpoints (by SHA-256) and readable;
    else None (none yet, damaged, made before the hashes were recorded, or of other weights)."""
    if not hashes or not (layout.accuracy_json.exists() and layout.accuracy_md.exists()):
        return None
    try:
        stored = ClassifierAccuracy.load(layout.accuracy_json)
    except DataError:
        return None
    return (
        stored if stored.checkpoint_sha256 == hashes and set(stored.models) == set(hashes) else None
    )
