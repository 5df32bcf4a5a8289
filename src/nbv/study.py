"""The stages of a study, each a function of (config, run folder) that resumes where it stopped.

The CLI calls exactly one of these per command; ``reproduce`` calls them in order.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError
from nbv.io import atomic_write_json, atomic_write_text

#: Paper Table I (accuracy %, rows: model, columns: test set).
PAPER_ACCURACY = {
    "objects": {"objects": 68.39, "robot": 6.22},
    "robot": {"objects": 27.94, "robot": 31.33},
    "robot_pre": {"objects": 21.28, "robot": 55.11},
}
MODEL_LABELS = {"objects": "M(S_objects)", "robot": "M(S_robot)", "robot_pre": "M_pre(S_robot)"}
MODEL_TRAIN_SET = {"objects": "objects", "robot": "robot", "robot_pre": "robot"}


def log(msg: str) -> None:
    print(msg, flush=True)


def record_time(run: Path, stage: str, seconds: float) -> None:
    """Add this call's wall time to ``timings.json`` (summed over resumed calls)."""
    path = run / "timings.json"
    data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    data[stage] = round(float(data.get(stage, 0.0)) + seconds, 2)
    atomic_write_json(path, data)


# ----------------------------------------------------------------------------- image sets
def generate_dataset(cfg: ExperimentConfig, run: Path) -> dict[str, Any]:
    from tqdm import tqdm

    from nbv.data.generate import generate_image_sets

    t0 = time.perf_counter()
    bar = tqdm(total=None, desc="image sets (chunks)", unit="chunk", disable=None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        manifest = generate_image_sets(cfg, run, progress)
    finally:
        bar.close()
    record_time(run, "dataset", time.perf_counter() - t0)
    return manifest


# ----------------------------------------------------------------------------- classifiers
def classifier_dir(run: Path, model: str) -> Path:
    return run / "classifiers" / model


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
        init = classifier_dir(run, "objects") / "best.pt"
        if not init.exists():
            raise DataError(
                f"M_pre(S_robot) is fine-tuned from M(S_objects), which is not trained in {str(run)!r}: "
                f"run `nbv classifier train --model objects --run {run}` first"
            )
    tr, va = data.indices("train"), data.indices("val")
    t0 = time.perf_counter()
    result = train_classifier(
        data.images.take(tr),
        data.labels[tr],
        data.images.take(va),
        data.labels[va],
        n_classes=len(data.class_names),
        cfg=cfg.classifier,
        out_dir=classifier_dir(run, model),
        seed=cfg.seed + list(MODEL_TRAIN_SET).index(model),
        init_checkpoint=init,
        log=lambda m: log(f"[{MODEL_LABELS[model]}] {m}"),
        class_names=data.class_names,
    )
    record_time(run, f"classifier_{model}", time.perf_counter() - t0)
    return result


def evaluate_classifiers(cfg: ExperimentConfig, run: Path) -> dict[str, Any]:
    """Every trained model on both test sets: the paper's table, per-class accuracy, confusion
    matrices (PNG + CSV) and UMAP embeddings of the softmax outputs."""
    from nbv.classifier import Predictor
    from nbv.classifier.metrics import accuracy, confusion_matrix, per_class_accuracy
    from nbv.data.generate import load_image_set
    from nbv.evaluate import plots

    t0 = time.perf_counter()
    sets = {s: load_image_set(run, s, cfg) for s in ("objects", "robot") if s in cfg.dataset.sets}
    out_dir = run / "classifiers"
    results: dict[str, Any] = {
        "preset": cfg.name,
        "image_size_px": cfg.scene.camera.size_px,
        "width": cfg.classifier.width,
        "models": {},
    }
    for model in MODEL_TRAIN_SET:
        ckpt = classifier_dir(run, model) / "best.pt"
        if not ckpt.exists():
            continue
        predictor = Predictor.from_checkpoint(ckpt, device=cfg.classifier.device, fast="fp32")
        entry: dict[str, Any] = {}
        for set_name, data in sets.items():
            te = data.indices("test")
            probs = predictor.predict_proba(data.images.take(te)[:])
            y, pred = data.labels[te], probs.argmax(1)
            n = len(data.class_names)
            cm = confusion_matrix(y, pred, n)
            stem = out_dir / model / f"test_{set_name}"
            np.savetxt(
                stem.with_name(stem.name + "_confusion.csv"),
                cm,
                delimiter=",",
                fmt="%.4f",
                header=",".join(data.class_names),
            )
            plots.confusion(
                cm,
                data.class_names,
                stem.with_name(stem.name + "_confusion.png"),
                f"{MODEL_LABELS[model]} on the {set_name} test set ({cfg.name})",
            )
            plots.umap_embedding(
                probs,
                y,
                data.class_names,
                stem.with_name(stem.name + "_umap.png"),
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
                "paper": PAPER_ACCURACY[model][set_name],
            }
        results["models"][model] = entry
    if not results["models"]:
        raise DataError(f"no trained classifier in {str(run)!r}: run `nbv classifier train` first")
    atomic_write_json(out_dir / "accuracy.json", results)
    atomic_write_text(out_dir / "accuracy.md", accuracy_markdown(results))
    record_time(run, "classifier_evaluate", time.perf_counter() - t0)
    return results


def accuracy_markdown(results: dict[str, Any]) -> str:
    lines = [
        f"Classifier accuracy (%) on the test sets, preset `{results['preset']}` "
        f"({results['image_size_px']} px, width x{results['width']}); paper (224 px, full width) in brackets.",
        "",
        "| model | object-only set (S_objects) | robot set (S_robot) |",
        "|---|---|---|",
    ]
    for model, entry in results["models"].items():
        cells = []
        for s in ("objects", "robot"):
            e = entry.get(s)
            cells.append(f"{e['accuracy']:.2f} ({e['paper']:.2f})" if e else "-")
        lines.append(f"| {MODEL_LABELS[model]} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"
