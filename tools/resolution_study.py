"""Dev tool: classifier accuracy vs image size vs network width vs time, for choosing the quick preset.

For every cell (image size x BasicNet width) it trains M(S_objects) and M(S_robot) with the quick
preset's recipe (same poses; the epochs may be lowered for the study, the same for every cell) and
records: test accuracy of M(S_objects) on the object-only set and of M(S_robot) on the robot set
(plus the cross-set numbers and per-class accuracy), training wall time, image-set generation
time, and inference ms per image (batch 1 and 64, Predictor inference="auto" and "fp32").

Layout under --root (default runs/study, git-ignored):
  data_s<px>/                 one run folder per image size that owns the image sets
  s<px>_w<width>_e<epochs>/   one run folder per cell (images/ links to data_s<px>/images), so
                              `nbv classifier evaluate --run ...` works on a cell as on any run
  results.json, results.md    everything measured, and the Markdown table

Resumable: image sets resume by chunk, training resumes from last.pt, and a cell whose results are
already in results.json is skipped. Run from the repository root, one experiment at a time:

  OMP_NUM_THREADS=1 .venv/bin/python tools/resolution_study.py --epochs 10 --lr-step-epochs 4

One view, window and seed per --root (``--view full|hand --window 0.25 --seed 1``), so that a
table never mixes them.

(docs/CLASSIFIER.md gives the exact calls behind its table.)

Times are wall times of this process; with --threads 1 on a machine whose other cores are busy
they are indicative only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from nbv.cli import add_set_argument

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=ROOT / "runs" / "study")
    p.add_argument("--sizes", type=int, nargs="+", default=[48, 64, 96, 128])
    p.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5])
    p.add_argument(
        "--skip",
        nargs="*",
        default=["48x1.0", "128x1.0"],
        help="cells to leave out, as SIZExWIDTH (default: 48x1.0 and 128x1.0, too slow / not needed)",
    )
    p.add_argument(
        "--epochs", type=int, default=0, help="epochs per model (0 = the quick preset's)"
    )
    p.add_argument(
        "--lr-step-epochs", type=int, default=0, help="StepLR interval (0 = the quick preset's)"
    )
    p.add_argument(
        "--patience", type=int, default=-1, help="early-stopping patience (-1 = the quick preset's)"
    )
    p.add_argument("--poses", type=int, default=0, help="poses per class (0 = the quick preset's)")
    p.add_argument(
        "--view",
        choices=["full", "hand"],
        default=None,
        help="scene.camera.view (default: the quick preset's); one view per --root",
    )
    p.add_argument(
        "--window", type=float, default=0.0, help="scene.camera.window_m (0 = the quick preset's)"
    )
    p.add_argument("--seed", type=int, default=0, help="the run's seed (poses, split, weights)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (training + inference)"
    )
    p.add_argument("--models", nargs="+", default=["objects", "robot"])
    add_set_argument(
        p,
        help="any other config value for every cell and its image sets, as nbv's --set "
        "(repeatable; not for a key this tool has its own flag for), e.g. the "
        "quick recipe before 2026-12-20: --lr-step-epochs 4 --set classifier.finetune_epochs=5 "
        "--set classifier.finetune_lr_step_epochs=0",
    )
    p.add_argument(
        "--table-only",
        action="store_true",
        help="rewrite results.md from results.json and print it",
    )
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- helpers


def width_tag(width: float) -> str:
    return f"{width:g}" if width != int(width) else f"{width:.1f}"


def cell_key(size: int, width: float, epochs: int) -> str:
    return f"s{size}_w{width_tag(width)}_e{epochs}"


def load_results(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"settings": {}, "datasets": {}, "cells": {}}


def save_results(path: Path, results: dict[str, Any]) -> None:
    from nbv.io import atomic_write_json, atomic_write_text

    atomic_write_json(path, results)
    atomic_write_text(path.with_suffix(".md"), markdown_table(results))


def time_inference(predictor: Any, images: Any, batch: int, min_images: int) -> float:
    """Median ms per image over repeated calls of ``batch`` images (after a warm-up)."""
    import numpy as np

    x = np.asarray(images[: max(batch, 1)])
    if len(x) < batch:  # tile a small test set up to the batch size
        x = np.concatenate([x] * (batch // len(x) + 1))[:batch]
    for _ in range(3 if batch > 1 else 10):
        predictor.predict_proba(x if batch > 1 else x[0])
    reps = max(5, min_images // batch)
    per_call = []
    for r in range(reps):
        one = x if batch > 1 else x[r % len(x)]
        t0 = time.perf_counter()
        predictor.predict_proba(one)
        per_call.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(per_call) / batch


def top_confusions(cm: Any, names: list[str], k: int = 5) -> list[dict[str, Any]]:
    """The k largest off-diagonal entries of a row-normalised confusion matrix."""
    import numpy as np

    off = np.array(cm, dtype=float)
    np.fill_diagonal(off, 0.0)
    flat = np.argsort(off, axis=None)[::-1][:k]
    out = []
    for f in flat:
        i, j = np.unravel_index(f, off.shape)
        if off[i, j] <= 0:
            break
        out.append(
            {"true": names[i], "predicted": names[j], "fraction": round(float(off[i, j]), 3)}
        )
    return out


# ----------------------------------------------------------------------------- stages


def ensure_dataset(
    root: Path, size: int, base: list[str], results: dict[str, Any]
) -> tuple[Path, dict[str, Any]]:
    from nbv.results import ImageSetManifest
    from nbv.run import RunLayout, open_run

    run = root / f"data_s{size}"
    # An existing run keeps its own config (the quick preset may have changed since).
    given = [] if RunLayout(run).config.exists() else [f"scene.camera.size_px={size}", *base]
    run, cfg = open_run(run, "quick" if given else None, given)
    manifest_path = RunLayout(run).manifest
    entry = results["datasets"].get(str(size))
    if entry is None or not manifest_path.exists():
        print(f"== image sets at {size} px -> {run}", flush=True)
        # In a subprocess: with one worker, nbv.data.generate builds its scene once per process,
        # so a second image size in this process would render at the first one's size.
        nbv = Path(sys.executable).with_name("nbv")
        subprocess.run([str(nbv), "dataset", "generate", "--run", str(run)], check=True)
        manifest = ImageSetManifest.load(manifest_path)
        timings = json.loads(RunLayout(run).timings.read_text())
        entry = {
            "run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
            "seconds": timings.get("dataset", 0.0),  # none: the image sets were there
            "images_per_set": manifest.images_per_set,
            "sets": manifest.sets,
            "workers": manifest.workers,
            "resampled": manifest.resampled,
        }
        results["datasets"][str(size)] = entry
    return run, entry


def run_cell(
    root: Path,
    data_run: Path,
    size: int,
    width: float,
    recipe: list[str],
    models: list[str],
    threads: int,
) -> dict[str, Any]:
    import torch

    from nbv.classifier import Predictor, agreement
    from nbv.classifier.metrics import accuracy, confusion_matrix, per_class_accuracy
    from nbv.data.generate import load_image_set
    from nbv.run import RunLayout, open_run
    from nbv.stages.classifiers import MODEL_TRAIN_SET, train_model

    overrides = [f"scene.camera.size_px={size}", f"classifier.width={width}", *recipe]
    key = cell_key(size, width, int(recipe_value(recipe, "classifier.epochs")))
    run = root / key
    given = [] if RunLayout(run).config.exists() else overrides
    run, cfg = open_run(run, "quick" if given else None, given)
    link = RunLayout(run).images
    if not link.exists():
        link.symlink_to(os.path.relpath(RunLayout(data_run).images, run))
    sets = {s: load_image_set(run, s, cfg) for s in ("objects", "robot")}
    cell: dict[str, Any] = {
        "size_px": size,
        "width": width,
        "epochs": cfg.classifier.epochs,
        "lr_step_epochs": cfg.classifier.lr_step_epochs,
        "patience": cfg.classifier.patience,
        "batch_size": cfg.classifier.batch_size,
        "bf16_training": bool(cfg.classifier.bf16),
        "n_train": int(len(sets["objects"].indices("train"))),
        "n_test": int(len(sets["objects"].indices("test"))),
        "run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
        "models": {},
    }
    for model in models:
        print(f"== {key}: train M({model})", flush=True)
        t0 = time.perf_counter()
        result = train_model(cfg, run, model)
        wall = time.perf_counter() - t0
        ckpt = RunLayout(run).classifier(model).best
        torch.set_num_threads(threads)
        ref = Predictor.from_checkpoint(ckpt, device="cpu", inference="fp32", threads=threads)
        fast = Predictor.from_checkpoint(ckpt, device="cpu", inference="auto", threads=threads)
        entry: dict[str, Any] = {
            "train_seconds": round(result.seconds, 1),
            "train_wall_seconds": round(wall, 1),
            "epochs_run": result.epochs_run,
            "seconds_per_epoch": round(result.seconds / max(result.epochs_run, 1), 2),
            "best_epoch": result.best_epoch,
            "best_val_accuracy": round(100.0 * result.best_val_accuracy, 2),
            "stopped_early": result.stopped_early,
            "auto_mode": fast.inference,
            "test": {},
        }
        for set_name, data in sets.items():
            te = data.indices("test")
            images = data.images.take(te)[:]
            y = data.labels[te]
            pred = ref.predict_proba(images).argmax(1)
            n = len(data.class_names)
            cm = confusion_matrix(y, pred, n)
            entry["test"][set_name] = {
                "accuracy": round(100.0 * accuracy(y, pred), 2),
                "accuracy_auto": round(100.0 * accuracy(y, fast.predict_labels(images)), 2),
                "agreement_auto_vs_fp32": round(agreement(fast, ref, images), 4),
                "per_class": {
                    c: round(v, 1)
                    for c, v in zip(
                        data.class_names,
                        (100.0 * per_class_accuracy(y, pred, n)).tolist(),
                        strict=True,
                    )
                },
                "top_confusions": top_confusions(cm, data.class_names),
            }
        own = sets[MODEL_TRAIN_SET[model]]
        timing_images = own.images.take(own.indices("test"))[:]
        entry["inference_ms_per_image"] = {
            f"{mode}_b{b}": round(time_inference(p, timing_images, b, 200), 3)
            for mode, p in (("auto", fast), ("fp32", ref))
            for b in (1, 64)
        }
        cell["models"][model] = entry
        print(
            f"   M({model}): test acc on own set {entry['test'][MODEL_TRAIN_SET[model]]['accuracy']:.2f} %, "
            f"train {entry['train_seconds']:.0f} s ({entry['seconds_per_epoch']:.1f} s/epoch), "
            f"infer {entry['inference_ms_per_image']}",
            flush=True,
        )
    cell["complete"] = True
    return cell


def recipe_value(recipe: list[str], key: str) -> str:
    for item in recipe:
        k, _, v = item.partition("=")
        if k == key:
            return v
    raise KeyError(key)


# ----------------------------------------------------------------------------- report


def markdown_table(results: dict[str, Any]) -> str:
    s = results.get("settings", {})
    qe = s.get("quick_epochs", {})
    budget_epochs = qe.get("objects", 0) + qe.get("robot", 0) + qe.get("robot_pre", 0)
    from nbv.config import view_words

    scene = view_words(s.get("view", "full"), s.get("window_m"))
    lines = [
        f"Test accuracy (%, {s.get('n_test', '?')} test images per set), {scene}, seed "
        f"{s.get('seed', 0)}, {s.get('poses', '?')} poses "
        f"per class, E epochs per model (StepLR every S), {s.get('threads', '?')} torch thread(s); "
        "times in seconds, inference in ms per image.",
        "",
        "| px | width | E / S | M(S_objects) on S_objects | M(S_robot) on S_robot | train s (both) "
        "| s/epoch (mean) | est. 3 models at quick epochs, s | image sets s "
        "| infer b1 auto / fp32 | infer b64 auto / fp32 |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    cells = sorted(
        results.get("cells", {}).values(), key=lambda c: (c["size_px"], -c["width"], c["epochs"])
    )
    for c in cells:
        m = c["models"]
        o, r = m.get("objects"), m.get("robot")
        acc_o = f"{o['test']['objects']['accuracy']:.1f}" if o else "-"
        acc_r = f"{r['test']['robot']['accuracy']:.1f}" if r else "-"
        train = sum(e["train_seconds"] for e in m.values())
        per_epoch = statistics.mean(e["seconds_per_epoch"] for e in m.values())
        ds = results.get("datasets", {}).get(str(c["size_px"]), {})
        inf = [e["inference_ms_per_image"] for e in m.values()]

        def avg(k: str, inf: list[dict[str, float]] = inf) -> float:
            return statistics.mean(i[k] for i in inf)

        mark = " *" if c.get("timing_note") else ""
        lines.append(
            f"| {c['size_px']}{mark} | {width_tag(c['width'])} | {c['epochs']} / {c['lr_step_epochs']} | {acc_o} | {acc_r} | {train:.0f} | {per_epoch:.1f} "
            f"| {per_epoch * budget_epochs:.0f} | {ds.get('seconds', float('nan')):.0f} "
            f"| {avg('auto_b1'):.2f} / {avg('fp32_b1'):.2f} | {avg('auto_b64'):.2f} / {avg('fp32_b64'):.2f} |"
        )
    notes = [
        f"{k}: {c['timing_note']}"
        for k, c in results.get("cells", {}).items()
        if c.get("timing_note")
    ]
    lines += [
        "",
        *(["\\* times disturbed: " + "; ".join(notes), ""] if notes else []),
        f"'est. 3 models at quick epochs' = mean s/epoch x ({qe.get('objects', '?')} + "
        f"{qe.get('robot', '?')} + {qe.get('robot_pre', '?')}) epochs, the quick preset's maximum "
        "for M(S_objects), M(S_robot) and M_pre(S_robot) (early stopping can only shorten it).",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from nbv.config import load_config
    from nbv.machine import processor_name

    root: Path = args.root
    root.mkdir(parents=True, exist_ok=True)
    out = root / "results.json"
    results = load_results(out)
    if args.table_only:
        from nbv.io import atomic_write_text

        atomic_write_text(out.with_suffix(".md"), markdown_table(results))
        print(markdown_table(results), end="")
        return 0

    torch.set_num_threads(args.threads)
    quick = load_config("quick", list(args.overrides))  # the recipe the cells train with
    epochs = args.epochs or quick.classifier.epochs
    lr_step = args.lr_step_epochs or quick.classifier.lr_step_epochs
    poses = args.poses or quick.dataset.poses
    view = args.view or quick.scene.camera.view
    window = args.window or quick.scene.camera.window_m
    patience = args.patience if args.patience >= 0 else quick.classifier.patience
    base = [
        "dataset.workers=1",
        f"dataset.poses={poses}",
        f"classifier.threads={args.threads}",
        f"scene.camera.view={view}",
        f"scene.camera.window_m={window}",
        f"seed={args.seed}",
    ]
    training = [
        f"classifier.epochs={epochs}",
        f"classifier.lr_step_epochs={lr_step}",
        f"classifier.patience={patience}",
    ]
    # the keys this tool sets itself (run_cell adds the size and the width): --set may not give
    # them again, or a cell would be filed under one value and trained with another
    own = {item.split("=", 1)[0] for item in [*base, *training]}
    own |= {"scene.camera.size_px", "classifier.width"}
    for item in args.overrides:
        if item.split("=", 1)[0].strip() in own:
            print(
                f"--set {item}: this key has its own flag or is set per cell "
                f"(--seed, --poses, --sizes, --view, --window, --widths, --epochs, "
                f"--lr-step-epochs, --patience, --threads)",
                file=sys.stderr,
            )
            return 2
    base += args.overrides  # in the image sets' config too, where a key is theirs
    recipe = [*base, *training]
    settings = {
        "view": view,
        "window_m": window if view == "hand" else None,
        "seed": args.seed,
        "poses": poses,
        "epochs": epochs,
        "lr_step_epochs": lr_step,
        "patience": patience,
        "overrides": list(args.overrides),
        "batch_size": quick.classifier.batch_size,
        "threads": args.threads,
        "quick_epochs": {
            "objects": quick.classifier.epochs,
            "robot": quick.classifier.epochs,
            "robot_pre": quick.classifier.finetune_epochs or quick.classifier.epochs,
        },
        "torch": torch.__version__,
        "cpu": processor_name(),
        "cpu_count": os.cpu_count(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
    }
    if results["settings"] and any(
        results["settings"].get(k, before) != settings[k]
        for k, before in (
            ("poses", None),
            ("threads", None),
            ("view", "full"),  # results from before the hand view were full-frame ones
            ("window_m", None),
            ("seed", 0),
            ("overrides", []),
        )
    ):
        print(
            f"{out} holds results for other settings ({results['settings']}); use another --root",
            file=sys.stderr,
        )
        return 2
    results["settings"] = {**results["settings"], **settings}
    skip = {s.lower() for s in args.skip}
    for size in args.sizes:
        cells = [w for w in args.widths if f"{size}x{width_tag(w)}" not in skip]
        if not cells:
            continue
        data_run, _ = ensure_dataset(root, size, base, results)
        save_results(out, results)
        for width in cells:
            key = cell_key(size, width, epochs)
            if results["cells"].get(key, {}).get("complete"):
                print(f"== {key}: done, skipped", flush=True)
                continue
            results["cells"][key] = run_cell(
                root, data_run, size, width, recipe, args.models, args.threads
            )
            results["settings"]["n_test"] = results["cells"][key]["n_test"]
            save_results(out, results)
    print(markdown_table(results), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
