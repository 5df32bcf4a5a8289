"""Classifier checkpoints: their format, saving, loading, and the check that one can be resumed.

``best.pt`` and ``last.pt`` are ``torch.save`` dicts marked with :data:`CHECKPOINT_FORMAT`; they
are loaded with ``weights_only=True`` (no code runs). ``last.pt`` also holds the optimiser, the
scheduler, the generators and a copy of the best epoch's payload, so training resumes exactly.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from nbv.classifier.basicnet import BasicNet
from nbv.config import ClassifierConfig
from nbv.errors import DataError, first_line
from nbv.io import atomic_open

#: Marks a file as one of ours, so a foreign ``.pt`` gives a clear error instead of a KeyError.
CHECKPOINT_FORMAT = "nbv.classifier/1"

#: Settings that must match for ``last.pt`` to be continued (``epochs`` may grow; device may change).
RESUME_KEYS = (
    "n_classes",
    "head",
    "width",
    "batch_size",
    "lr",
    "weight_decay",
    "lr_step_epochs",
    "lr_gamma",
    "rotation_deg",
    "hflip",
    "seed",
    "n_train",
    "n_val",
    "image_shape",
    "finetune",
)


def hash_record(path: Path | str) -> Path:
    """``<checkpoint>.sha256``, written by :func:`save` beside the file: its SHA-256 in the
    format of ``sha256sum`` (so ``sha256sum -c best.pt.sha256`` checks it too)."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def _verify(path: Path, data: bytes) -> None:
    """A checkpoint whose bytes differ from the SHA-256 recorded when it was written is refused
    (weights with a few bytes changed still load, and would be used silently). A checkpoint
    without a record (written by an nbv before it) is read as before."""
    record = hash_record(path)
    if not record.exists():
        return
    if hashlib.sha256(data).hexdigest() not in _recorded(record):
        again = (
            "the model is trained again from its first epoch"
            if path.name == "last.pt"
            else "it is restored from last.pt, or trained again"
        )
        raise DataError(
            f"classifier checkpoint {str(path)!r} does not match the SHA-256 recorded when it "
            f"was written ({record.name}): it is damaged; delete it and rerun `nbv classifier "
            f"train` (or `nbv reproduce`) on the run: {again}"
        )


def _recorded(record: Path) -> set[str]:
    """The hashes a record lists (one per line, ``sha256sum``'s format; none: unreadable)."""
    try:
        lines = record.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError):
        return set()
    return {line.split()[0] for line in lines if line.split()}


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read one of our checkpoints; any damage becomes a one-line :class:`DataError` (checked
    against its :func:`hash_record` first, then by loading)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"classifier checkpoint {str(path)!r} does not exist")
    raw = path.read_bytes()  # read once: checked, then loaded
    _verify(path, raw)
    try:
        data = torch.load(io.BytesIO(raw), map_location=map_location, weights_only=True)
    except (
        RuntimeError,
        EOFError,
        OSError,
        ValueError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
    ) as exc:
        raise DataError(
            f"classifier checkpoint {str(path)!r} is truncated or corrupted ({first_line(exc)}); "
            "delete it and rerun the same command"
        ) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT or "model" not in data:
        raise DataError(
            f"{str(path)!r} is not an nbv classifier checkpoint (format {CHECKPOINT_FORMAT}); "
            "delete it and rerun the same command"
        )
    return data


def model_from_checkpoint(data: dict[str, Any], path: Path | str = "<checkpoint>") -> BasicNet:
    """Rebuild the BasicNet a checkpoint describes and load its weights."""
    try:
        arch = data["architecture"]
        model = BasicNet(
            n_classes=int(arch["n_classes"]),
            head=str(arch["head"]),
            width=float(arch["width"]),
            in_channels=int(arch["in_channels"]),
            image_size_px=int(arch["image_size_px"]),
        )
        model.load_state_dict(data["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise DataError(
            f"classifier checkpoint {str(path)!r} does not match BasicNet ({first_line(exc)}); "
            "delete it and rerun the same command"
        ) from None
    return model


def model_payload(
    model: BasicNet, arch: dict[str, object], names: list[str], cfg: ClassifierConfig, seed: int
) -> dict[str, Any]:
    """The part of a checkpoint :meth:`Predictor.from_checkpoint` needs to rebuild the model."""
    return {
        "format": CHECKPOINT_FORMAT,
        "architecture": dict(arch),
        # cloned: the payload of the best epoch is kept (in last.pt) while training goes on
        "model": {
            k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()
        },
        "class_names": list(names),
        "config": dataclasses.asdict(cfg),
        "seed": int(seed),
    }


def save(path: Path, payload: dict[str, Any]) -> None:
    """Atomically, with its SHA-256 in :func:`hash_record`. Through a file object: torch.save
    names the zip archive inside after a path it is given, which here would be the random
    temporary name, so equal payloads made different files (and their hashes, stored in
    metrics.json, differed between identical runs). The record lists the new hash (beside the
    old one) before the checkpoint is replaced, so a kill between the writes never leaves a
    checkpoint that its record refuses."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    new = f"{hashlib.sha256(data).hexdigest()}  {path.name}\n"
    record = hash_record(path)
    # the record lists the new hash before the file changes, and the old one until it has
    # (both during the swap): a kill between the writes leaves a file its record accepts
    old = ""
    if path.exists():  # its hash is the record's (a file of an nbv before records: hashed)
        hashes = _recorded(record) or {hashlib.sha256(path.read_bytes()).hexdigest()}
        old = "".join(f"{h}  {path.name}\n" for h in sorted(hashes))
    if old != new:
        with atomic_open(record) as fh:
            fh.write((new + old).encode("ascii"))
    with atomic_open(path) as fh:
        fh.write(data)
    with atomic_open(record) as fh:
        fh.write(new.encode("ascii"))


def check_resumable(
    state: dict[str, Any], recipe: dict[str, Any], path: Path, out_dir: Path
) -> None:
    old = state.get("recipe")
    if not isinstance(old, dict):
        raise DataError(
            f"{str(path)!r} is not a resumable training checkpoint; delete it and rerun the same command"
        )
    for key in RESUME_KEYS:
        if old.get(key) != recipe[key]:
            raise DataError(
                f"{str(path)!r} belongs to a run with {key}={old.get(key)!r} (now {recipe[key]!r}); "
                f"use another output folder or delete {str(out_dir)!r} to start over"
            )


def load_init_weights(model: BasicNet, path: Path) -> None:
    data = load_checkpoint(path)
    ours, theirs = model.architecture(), dict(data.get("architecture") or {})
    keys = ["n_classes", "head", "width", "in_channels"] + (
        ["image_size_px"] if model.head == "code" else []
    )
    for key in keys:
        if theirs.get(key) != ours[key]:
            raise DataError(
                f"init checkpoint {str(path)!r} has {key}={theirs.get(key)!r}, "
                f"this run needs {ours[key]!r}"
            )
    try:
        model.load_state_dict(data["model"])
    except RuntimeError as exc:
        raise DataError(
            f"init checkpoint {str(path)!r} does not fit BasicNet ({first_line(exc)})"
        ) from None
