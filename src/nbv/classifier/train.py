"""Training BasicNet with the paper's recipe, resumably and reproducibly.

Recipe (the released implementation's): Adam (lr 1e-3, weight decay 1e-4), batch 32, the learning
rate divided by 10 every 30 epochs, random rotation up to +-45 deg, cross-entropy, and the
best-validation checkpoint kept. Differences from the original, on purpose:

* horizontal flips are off by default (``cfg.hflip``): a flip turns an object into its mirror image,
  and several TEOS distractors are mirror images of objects;
* rotated-in corners are filled with white, the renderer's background, not black;
* everything is seeded: one ``torch.Generator`` drives shuffling and augmentation, so a run on the
  CPU is bit-for-bit repeatable, and a run resumed from ``last.pt`` ends with the same weights as an
  uninterrupted one;
* images stay uint8 (possibly memory-mapped) and only one batch at a time becomes float.

Fine-tuning (the paper's M_pre(S_robot) from M(S_objects)) passes ``init_checkpoint``: the weights
are loaded, the optimiser and schedule start fresh.
"""

from __future__ import annotations

import io
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nbv.classifier.basicnet import BasicNet, preprocess, white_normalised
from nbv.classifier.checkpoint import (
    check_resumable,
    load_checkpoint,
    load_init_weights,
    model_payload,
    save,
)
from nbv.classifier.predict import autocast_context, bf16_is_fast, resolve_device
from nbv.config import ClassifierConfig
from nbv.errors import DataError, first_line
from nbv.io import atomic_write_text

HISTORY_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "train_accuracy",
    "val_loss",
    "val_accuracy",
    "seconds",
)


class ImageSource(Protocol):
    """uint8 images (N, H, W, C) indexable by slices and index arrays: an ndarray, a memmap, or
    a lazy view over dataset chunks (:class:`nbv.data.generate.ChunkedImages`)."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def ndim(self) -> int: ...

    @property
    def dtype(self) -> np.dtype: ...

    def __len__(self) -> int: ...

    def __getitem__(self, idx: Any) -> np.ndarray: ...


@dataclass(frozen=True)
class TrainResult:
    """What a training run produced.

    ``seconds`` is the wall time spent in epochs over all sessions of this run (resumes included);
    ``checkpoint`` is the best-validation ``best.pt``.
    """

    best_val_accuracy: float
    best_epoch: int
    epochs_run: int
    seconds: float
    checkpoint: Path
    stopped_early: bool = False
    #: epochs this call trained (0: it found the training done)
    epochs_this_call: int = 0


# ----------------------------------------------------------------------------- augmentation


def augment_batch(
    x: torch.Tensor,
    generator: torch.Generator,
    rotation_deg: float,
    hflip: bool,
) -> torch.Tensor:
    """Randomly rotate (about the image centre, white fill) and optionally flip a normalised batch.

    The random numbers come from ``generator`` on the CPU whatever the device, so the same seed
    gives the same augmentation on CPU and GPU. Rotation uses ``affine_grid``/``grid_sample``
    (bilinear); sampling ``x - white`` with zero padding and adding ``white`` back fills the
    corners with the background colour.
    """
    n, c, h, w = x.shape
    if rotation_deg > 0:
        angles = (torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1) * math.radians(
            rotation_deg
        )
        cos, sin = torch.cos(angles), torch.sin(angles)
        # Rotation in pixel units, expressed in affine_grid's [-1, 1] coordinates (aspect-correct).
        theta = torch.zeros(n, 2, 3, dtype=torch.float64)
        theta[:, 0, 0] = cos
        theta[:, 0, 1] = -sin * (h / w)
        theta[:, 1, 0] = sin * (w / h)
        theta[:, 1, 1] = cos
        theta = theta.to(device=x.device, dtype=x.dtype)
        grid = F.affine_grid(theta, [n, c, h, w], align_corners=False)
        white = white_normalised(c, x.device).to(x.dtype)
        x = F.grid_sample(
            x - white, grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )
        x = x + white
    if hflip:
        flip = (torch.rand(n, generator=generator) < 0.5).to(x.device).view(n, 1, 1, 1)
        x = torch.where(flip, x.flip(3), x)
    return x


# ----------------------------------------------------------------------------- training


def train_classifier(
    train_images: ImageSource,
    train_labels: np.ndarray,
    val_images: ImageSource,
    val_labels: np.ndarray,
    n_classes: int,
    cfg: ClassifierConfig,
    out_dir: Path,
    seed: int,
    init_checkpoint: Path | None = None,
    log: Callable[[str], Any] = print,
    class_names: Sequence[str] | None = None,
) -> TrainResult:
    """Train BasicNet on uint8 NHWC images; resume from ``out_dir/last.pt`` when it exists.

    Writes into ``out_dir``: ``best.pt`` (best validation accuracy so far), ``last.pt`` (everything
    needed to continue: model, optimiser, scheduler, epoch, best metric, RNG states), ``history.csv``
    and TensorBoard scalars under ``tensorboard/``. All files are written atomically.

    Args:
        train_images, val_images: uint8 (N, H, W, C), e.g. ``np.memmap`` chunks of a dataset.
        train_labels, val_labels: int class ids (N,).
        n_classes: number of classes (the Linear layer's outputs).
        cfg: the recipe; ``cfg.finetune_epochs``, ``cfg.finetune_lr`` and
            ``cfg.finetune_lr_step_epochs`` replace ``cfg.epochs``, ``cfg.lr`` and
            ``cfg.lr_step_epochs`` when fine-tuning (where they are not 0).
        out_dir: the run folder.
        seed: seeds model initialisation, shuffling and augmentation.
        init_checkpoint: start from these weights (fine-tuning) with a fresh optimiser.
        log: receives one line per epoch.
        class_names: stored in the checkpoints (default ``class_0`` ...).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    y_train = _check_split("train", train_images, train_labels, n_classes)
    y_val = _check_split("validation", val_images, val_labels, n_classes)
    if len(y_val) == 0:
        raise DataError("the validation split is empty: best-checkpoint selection needs one")
    if tuple(train_images.shape[1:]) != tuple(val_images.shape[1:]):
        raise DataError(
            f"train images {tuple(train_images.shape[1:])} and validation images "
            f"{tuple(val_images.shape[1:])} differ in shape"
        )
    names = [f"class_{i}" for i in range(n_classes)] if class_names is None else list(class_names)
    if len(names) != n_classes:
        raise ValueError(f"{len(names)} class names for {n_classes} classes")
    _, h, w, channels = train_images.shape
    if cfg.head == "code" and h != w:
        raise DataError(f"head 'code' needs square images (got {h}x{w} px)")

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    use_bf16 = bool(cfg.bf16 and bf16_is_fast(device))
    finetune = init_checkpoint is not None

    def recipe_value(own: Any, base: Any) -> Any:  # a finetune_* key replaces its base, if set
        return own if finetune and own > 0 else base

    epochs_total = recipe_value(cfg.finetune_epochs, cfg.epochs)
    lr = recipe_value(cfg.finetune_lr, cfg.lr)
    step = recipe_value(cfg.finetune_lr_step_epochs, cfg.lr_step_epochs)
    recipe = {
        "n_classes": int(n_classes),
        "head": cfg.head,
        "width": float(cfg.width),
        "batch_size": int(cfg.batch_size),
        "lr": float(lr),
        "weight_decay": float(cfg.weight_decay),
        "lr_step_epochs": int(step),
        "lr_gamma": float(cfg.lr_gamma),
        "rotation_deg": float(cfg.rotation_deg),
        "hflip": bool(cfg.hflip),
        "seed": int(seed),
        "n_train": len(y_train),
        "n_val": len(y_val),
        "image_shape": [int(h), int(w), int(channels)],
        "finetune": finetune,
    }

    torch.manual_seed(seed)
    model = BasicNet(n_classes, cfg.head, cfg.width, in_channels=channels, image_size_px=h)
    model = model.to(device).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimiser = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimiser, step_size=step, gamma=cfg.lr_gamma)
    generator = torch.Generator().manual_seed(seed)

    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    start_epoch, best_acc, best_epoch, bad_epochs = 1, -1.0, 0, 0
    history: list[dict[str, float]] = []
    seconds_before, stopped_early = 0.0, False
    best: dict[str, Any] | None = None  # the best epoch's payload, kept in last.pt too
    if last_path.exists():
        state = load_checkpoint(last_path)
        check_resumable(state, recipe, last_path, out_dir)
        try:
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimiser"])
            scheduler.load_state_dict(state["scheduler"])
            generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise DataError(
                f"classifier checkpoint {str(last_path)!r} cannot be resumed ({first_line(exc)}); "
                "delete it and rerun the same command"
            ) from None
        start_epoch = int(state["epoch"]) + 1
        best_acc, best_epoch = float(state["best_val_accuracy"]), int(state["best_epoch"])
        bad_epochs = int(state["bad_epochs"])
        history = list(state["history"])
        seconds_before, stopped_early = float(state["seconds"]), bool(state["stopped_early"])
        best = state.get("best")
        log(f"resuming {last_path} after epoch {start_epoch - 1} (best {best_acc:.4f})")
        _restore_best(best_path, best, last_path, log)
    elif init_checkpoint is not None:
        load_init_weights(model, Path(init_checkpoint))
        log(f"fine-tuning from {init_checkpoint}")

    arch = model.architecture()
    log(
        f"training BasicNet(head={cfg.head}, width={cfg.width}) on {len(y_train)} images "
        f"({h}x{w} px), {n_classes} classes, device {device}, bf16 {'on' if use_bf16 else 'off'}"
    )

    from torch.utils.tensorboard import SummaryWriter  # lazy: costs a second to import

    writer = SummaryWriter(
        log_dir=str(out_dir / "tensorboard"), purge_step=start_epoch if start_epoch > 1 else None
    )
    seconds = seconds_before
    epochs_before = len(history)
    try:
        for epoch in range(start_epoch, epochs_total + 1):
            if stopped_early:
                break
            t0 = time.perf_counter()
            lr = optimiser.param_groups[0]["lr"]
            train_loss, train_acc = _train_one_epoch(
                model, optimiser, train_images, y_train, cfg, device, use_bf16, generator, epoch
            )
            scheduler.step()
            val_loss, val_acc = _evaluate(
                model, val_images, y_val, cfg.batch_size, device, use_bf16
            )
            epoch_s = time.perf_counter() - t0
            seconds += epoch_s

            if val_acc > best_acc:
                best_acc, best_epoch, bad_epochs = val_acc, epoch, 0
                best = model_payload(model, arch, names, cfg, seed)
                best.update(epoch=epoch, val_accuracy=val_acc)
                save(best_path, best)
            else:
                bad_epochs += 1
            stopped_early = cfg.patience > 0 and bad_epochs >= cfg.patience

            row = {
                "epoch": epoch,
                "lr": lr,
                "train_loss": train_loss,
                "train_accuracy": train_acc,
                "val_loss": val_loss,
                "val_accuracy": val_acc,
                "seconds": epoch_s,
            }
            history.append(row)
            atomic_write_text(out_dir / "history.csv", _history_csv(history))
            for key in ("train_loss", "val_loss"):
                writer.add_scalar(f"loss/{key[:-5]}", row[key], epoch)
            for key in ("train_accuracy", "val_accuracy"):
                writer.add_scalar(f"accuracy/{key[:-9]}", row[key], epoch)
            writer.add_scalar("lr", lr, epoch)
            writer.flush()

            last = model_payload(model, arch, names, cfg, seed)
            last.update(
                epoch=epoch,
                recipe=recipe,
                optimiser=optimiser.state_dict(),
                scheduler=scheduler.state_dict(),
                generator=generator.get_state(),
                torch_rng=torch.get_rng_state(),
                best_val_accuracy=best_acc,
                best_epoch=best_epoch,
                bad_epochs=bad_epochs,
                history=history,
                seconds=seconds,
                stopped_early=stopped_early,
                best=best,
            )
            save(last_path, last)
            log(
                f"epoch {epoch}/{epochs_total}: train loss {train_loss:.4f} acc {train_acc:.4f}, "
                f"val loss {val_loss:.4f} acc {val_acc:.4f} (best {best_acc:.4f} @ {best_epoch}), "
                f"lr {lr:.2e}, {epoch_s:.1f} s"
            )
            if stopped_early:
                log(f"early stop: no validation improvement for {cfg.patience} epochs")
    finally:
        writer.close()

    return TrainResult(
        best_val_accuracy=best_acc,
        best_epoch=best_epoch,
        epochs_run=len(history),
        seconds=seconds,
        checkpoint=best_path,
        stopped_early=stopped_early,
        epochs_this_call=len(history) - epochs_before,
    )


def _restore_best(
    best_path: Path, best: dict[str, Any] | None, last_path: Path, log: Callable[[str], Any]
) -> None:
    """A missing or damaged ``best.pt`` is written again from the copy of it in ``last.pt``."""
    try:
        load_checkpoint(best_path)
        return
    except DataError:
        pass
    if best is None:
        raise DataError(
            f"{str(best_path)!r} is missing or damaged and {str(last_path)!r} (an older nbv's) has "
            f"no copy of it: delete {str(last_path)!r} too and rerun to train this model again"
        )
    save(best_path, best)
    log(f"restored {best_path} from {last_path}")


def _train_one_epoch(
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    images: ImageSource,
    labels: np.ndarray,
    cfg: ClassifierConfig,
    device: torch.device,
    use_bf16: bool,
    generator: torch.Generator,
    epoch: int,
) -> tuple[float, float]:
    """One pass over a fresh permutation; returns (mean loss, accuracy) on the augmented batches."""
    from tqdm.auto import tqdm

    model.train()
    n = len(labels)
    order = torch.randperm(n, generator=generator).numpy()
    starts = list(range(0, n, cfg.batch_size))
    if n > 1 and n - starts[-1] == 1:
        starts.pop()  # a lone last sample cannot give BatchNorm batch statistics
    loss_sum = torch.zeros((), dtype=torch.float64, device=device)
    correct = torch.zeros((), dtype=torch.int64, device=device)
    seen = 0
    bar = tqdm(starts, desc=f"epoch {epoch}", leave=False, disable=not sys.stderr.isatty())
    for start in bar:
        # Sorted indices read a memmap front to back; the order inside a batch does not matter.
        idx = np.sort(order[start : start + cfg.batch_size])
        x = preprocess(np.asarray(images[idx]), device)
        y = torch.from_numpy(labels[idx]).to(device)
        x = augment_batch(x, generator, cfg.rotation_deg, cfg.hflip)
        x = x.contiguous(memory_format=torch.channels_last)
        optimiser.zero_grad(set_to_none=True)
        with autocast_context(device, use_bf16):
            logits = model(x)
        loss = F.cross_entropy(logits.float(), y)
        loss.backward()
        optimiser.step()
        loss_sum += loss.detach().double() * len(idx)
        correct += (logits.detach().argmax(1) == y).sum()
        seen += len(idx)
    return float(loss_sum) / max(seen, 1), int(correct) / max(seen, 1)


def _evaluate(
    model: nn.Module,
    images: ImageSource,
    labels: np.ndarray,
    batch_size: int,
    device: torch.device,
    use_bf16: bool,
) -> tuple[float, float]:
    """(mean cross-entropy, accuracy) in eval mode, one batch of floats at a time."""
    model.eval()
    loss_sum, correct = 0.0, 0
    with torch.inference_mode():
        for start in range(0, len(labels), batch_size):
            x = preprocess(np.asarray(images[start : start + batch_size]), device)
            y = torch.from_numpy(labels[start : start + batch_size]).to(device)
            with autocast_context(device, use_bf16):
                logits = model(x).float()
            loss_sum += float(F.cross_entropy(logits, y, reduction="sum"))
            correct += int((logits.argmax(1) == y).sum())
    return loss_sum / len(labels), correct / len(labels)


# ----------------------------------------------------------------------------- helpers


def _check_split(name: str, images: ImageSource, labels: np.ndarray, n_classes: int) -> np.ndarray:
    if images.ndim != 4 or images.dtype != np.uint8:
        raise DataError(
            f"{name} images must be uint8 (N, H, W, C) (got {images.dtype} {tuple(images.shape)})"
        )
    y = np.asarray(labels).astype(np.int64, copy=False).reshape(-1)
    if len(y) != len(images):
        raise DataError(f"{name}: {len(images)} images but {len(y)} labels")
    if len(y) and (y.min() < 0 or y.max() >= n_classes):
        raise DataError(f"{name} labels must be in [0, {n_classes}) (got {y.min()}..{y.max()})")
    return np.ascontiguousarray(y)


def _history_csv(history: list[dict[str, float]]) -> str:
    buf = io.StringIO()
    buf.write(",".join(HISTORY_COLUMNS) + "\n")
    for row in history:
        buf.write(",".join(_fmt(row[c]) for c in HISTORY_COLUMNS) + "\n")
    return buf.getvalue()


def _fmt(v: float) -> str:
    return str(int(v)) if isinstance(v, int) else repr(float(v))
