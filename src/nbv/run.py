"""Run folders: one folder holds everything a study produced, with its resolved config.yaml.

The first command that touches a run folder writes the config; every later command reads it, so a
study cannot silently mix settings. Passing a config that differs from the stored one is an error
that names the first differing key.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from nbv.config import (
    ExperimentConfig,
    deep_merge,
    from_dict,
    load_config,
    load_raw,
    load_yaml,
    save_config,
    stored_config,
    to_dict,
    validate,
    with_overrides,
    yaml_error,
)
from nbv.errors import ConfigError


def read_times(path: Path, what: str = "stage timings") -> dict[str, Any]:
    """The seconds recorded in ``path`` (``timings.json`` or ``wall_time.json``; {} before the
    first): a damaged file is a one-line error naming it."""
    from nbv.io import read_json

    return read_json(path, what) if path.exists() else {}


def pending_times(path: Path) -> Path:
    """Where the calls of a stage that are running, or were cut short, keep their seconds so
    far (``timings.pending.json`` beside ``timings.json``; :class:`nbv.stages.StageClock` keeps it)."""
    return path.with_name(f"{path.stem}.pending.json")


def first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else f"{prefix[:-1]}: run has {a!r}, given {b!r}"


def open_run(
    run_dir: Path | str, config: str | None = None, overrides: Iterable[str] = ()
) -> tuple[Path, ExperimentConfig]:
    """Create or reopen a run folder; return it and its config (validated before any work)."""
    run = Path(run_dir)
    stored = RunLayout(run).config
    overrides = list(overrides)
    if stored.exists():
        # what to do with a damaged stored config: nbv wrote it from a preset and overrides,
        # and `nbv config show` writes the same file again
        advice = (
            f"restore it (`nbv config show --config PRESET [--set KEY=VALUE ...] > {stored}` "
            "with the preset and overrides the run was made with), or start a new --run folder"
        )
        try:
            data = load_yaml(stored.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(
                f"{stored}: damaged, not valid YAML ({yaml_error(exc)}); {advice}"
            ) from None
        except UnicodeDecodeError:
            raise ConfigError(f"{stored}: damaged, not text; {advice}") from None
        except OSError as exc:
            raise ConfigError(f"{stored}: cannot be read ({exc.strerror})") from None
        cfg = stored_config(data, str(stored), advice)
        if config is not None or overrides:
            given = load_config(config, overrides) if config else with_overrides(cfg, *overrides)
            validate(given)
            diff = first_difference(to_dict(cfg), to_dict(given))
            if diff and _untouched(run):  # nothing was made with the stored config yet
                _check_device(given)
                save_config(given, stored)
                return run, given
            if diff:
                raise ConfigError(
                    f"run folder {str(run)!r} was made with another config ({diff}); "
                    "use a new --run folder, or leave out --config/--set"
                )
        return run, cfg
    cfg = load_config(config or "quick", overrides)
    _check_device(cfg)
    if run.exists() and not run.is_dir():
        raise ConfigError(f"--run {str(run)!r}: exists and is not a folder")
    if run.is_dir() and any(p.name != LOCK_FILE for p in run.iterdir()):
        raise ConfigError(
            f"--run {str(run)!r}: a folder that is not empty and is not an nbv run (no "
            "config.yaml); give a new or empty folder"
        )
    try:
        run.mkdir(parents=True, exist_ok=True)
        save_config(cfg, stored)
    except OSError as exc:
        raise ConfigError(f"--run {str(run)!r}: cannot write there ({exc.strerror})") from None
    return run, cfg


@dataclass(frozen=True)
class ImageFiles:
    """``images/``: the image sets in chunks, each chunk's metadata, and the manifest."""

    dir: Path

    @property
    def manifest(self) -> Path:
        return self.dir / "manifest.json"

    def images(self, set_name: str, chunk: int) -> Path:
        return self.dir / set_name / f"chunk_{chunk:05d}.npy"

    def meta(self, chunk: int) -> Path:
        return self.dir / "meta" / f"chunk_{chunk:05d}.npz"


@dataclass(frozen=True)
class ClassifierFiles:
    """``classifiers/<model>/``: checkpoints, TensorBoard, and its test-set figures."""

    dir: Path

    @property
    def best(self) -> Path:
        return self.dir / "best.pt"

    @property
    def last(self) -> Path:
        return self.dir / "last.pt"

    def test_file(self, test_set: str, kind: str, suffix: str = "png") -> Path:
        """``test_<set>_<kind>.<suffix>``: kind ``confusion`` (png, csv) or ``umap`` (png)."""
        return self.dir / f"test_{test_set}_{kind}.{suffix}"


@dataclass(frozen=True)
class AgentFiles:
    """``agents/<agent>/``: the kept model, validation, checkpoints, training summary."""

    dir: Path

    @property
    def best(self) -> Path:
        return self.dir / "best_model.zip"

    @property
    def validation(self) -> Path:
        return self.dir / "validation.csv"

    @property
    def validation_random(self) -> Path:
        """Random views' validation on the same starts: the reference line of the curve."""
        return self.dir / "validation_random.json"

    @property
    def training(self) -> Path:
        return self.dir / "training.json"

    @property
    def checkpoints(self) -> Path:
        return self.dir / "checkpoints"

    @property
    def config(self) -> Path:
        """The agent's own resolved config (its preset on top of the run's)."""
        return self.dir / "config.yaml"

    @property
    def tensorboard(self) -> Path:
        return self.dir / "tensorboard"

    def checkpoint(self, step: int) -> Path:
        return self.checkpoints / f"step_{step:09d}"


@dataclass(frozen=True)
class EvalFiles:
    """``eval/<agent>/``: one folder per policy (steps.csv, metrics.json), figures, summary."""

    dir: Path

    def steps(self, policy: str) -> Path:
        return self.dir / policy / "steps.csv"

    def metrics(self, policy: str) -> Path:
        return self.dir / policy / "metrics.json"

    @property
    def summary(self) -> Path:
        return self.dir / "summary.json"

    def figure(self, name: str) -> Path:
        return self.dir / name


@dataclass(frozen=True)
class RunLayout:
    """Where everything of a run lives: the one place a path inside a run folder is spelled.

    ``RunLayout(run).classifier("objects").best`` is ``run/classifiers/objects/best.pt``.
    """

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def images(self) -> Path:
        """The image sets' folder (its files: :attr:`image_files`)."""
        return self.root / "images"

    @property
    def image_files(self) -> ImageFiles:
        return ImageFiles(self.images)

    @property
    def manifest(self) -> Path:
        return self.image_files.manifest

    @property
    def classifiers(self) -> Path:
        return self.root / "classifiers"

    def classifier(self, model: str) -> ClassifierFiles:
        return ClassifierFiles(self.classifiers / model)

    @property
    def accuracy_json(self) -> Path:
        return self.classifiers / "accuracy.json"

    @property
    def accuracy_md(self) -> Path:
        return self.classifiers / "accuracy.md"

    @property
    def agents(self) -> Path:
        return self.root / "agents"

    def agent(self, name: str) -> AgentFiles:
        return AgentFiles(self.agents / name)

    def all_agents(self) -> list[AgentFiles]:
        """Every agent folder of the run, in name order."""
        return [AgentFiles(d) for d in sorted(self.agents.glob("*")) if d.is_dir()]

    def validation_starts(self, mode: str) -> Path:
        """The validation start poses, shared by every agent of a scene mode."""
        return self.agents / f"val_starts_{mode}.npz"

    @property
    def validation_figure(self) -> Path:
        return self.agents / "validation.png"

    @property
    def evals(self) -> Path:
        return self.root / "eval"

    def evaluation(self, agent: str) -> EvalFiles:
        return EvalFiles(self.evals / agent)

    def all_evaluations(self) -> list[EvalFiles]:
        """Every evaluated agent's folder, in name order."""
        return [EvalFiles(d) for d in sorted(self.evals.glob("*")) if d.is_dir()]

    def eval_starts(self, mode: str) -> Path:
        """The evaluation start poses, shared by every agent of a scene mode and the baselines."""
        return self.evals / f"starts_{mode}.npz"

    @property
    def timings(self) -> Path:
        return self.root / "timings.json"

    @property
    def wall_time(self) -> Path:
        return self.root / "wall_time.json"

    @property
    def provenance(self) -> Path:
        """What made each stage's results: nbv's version and commit, the machine, the date."""
        return self.root / "provenance.json"

    @property
    def timings_lock(self) -> Path:
        """Held while a stage adds its time to ``timings.json`` or ``wall_time.json``."""
        return self.root / ".timings.lock"

    @property
    def report_md(self) -> Path:
        return self.root / "report.md"

    @property
    def report_html(self) -> Path:
        return self.root / "report.html"


LOCK_FILE = ".nbv.lock"


class RunLock:
    """An exclusive lock on a run folder for one command (``flock`` on ``.nbv.lock``): a second
    nbv process on the same folder is refused with the holder's pid and command line. The OS
    drops the lock when the holder dies, so a crash never leaves the folder locked."""

    def __init__(self, run: Path) -> None:
        import fcntl
        import os
        import sys

        self.path = run / LOCK_FILE
        self._fh = open(self.path, "a+")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.seek(0)
            holder = self._fh.read().strip() or "unknown"
            self._fh.close()
            raise ConfigError(
                f"run folder {str(run)!r} is in use by another nbv process ({holder}); wait for "
                "it to finish, or use another --run folder"
            ) from None
        self._fh.seek(0)
        self._fh.truncate()
        self._fh.write(f"pid {os.getpid()}: {' '.join(sys.argv)}\n")
        self._fh.flush()

    def release(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def _check_device(cfg: ExperimentConfig) -> None:
    """A CUDA device asked for on a machine without one fails here, before any work."""
    wanted = [d for d in (cfg.classifier.device, cfg.agent.device) if d.startswith("cuda")]
    if not wanted:
        return
    import torch

    if not torch.cuda.is_available():
        raise ConfigError(
            f"classifier.device / agent.device: invalid value {wanted[0]!r} on this machine "
            "(no CUDA device; allowed: auto, cpu)"
        )


def _untouched(run: Path) -> bool:
    """The folder holds nothing but its config.yaml (and empty folders, and its lock)."""
    files = [p for p in run.rglob("*") if not p.is_dir()] if run.is_dir() else []
    return sorted(p.relative_to(run) for p in files if p.name != LOCK_FILE) == [Path("config.yaml")]


def discard_if_untouched(run: Path, folder_existed: bool) -> bool:
    """Undo :func:`open_run` of a new run folder that a failed command left with nothing but its
    config.yaml (and empty folders), so the same folder can be used again with another config.
    Returns whether it was undone."""
    if not _untouched(run):
        return False
    RunLayout(run).config.unlink()
    (run / LOCK_FILE).unlink(missing_ok=True)
    for d in sorted((p for p in run.rglob("*") if p.is_dir()), reverse=True):
        d.rmdir()
    if not folder_existed:
        run.rmdir()
    return True


def overlay(cfg: ExperimentConfig, preset: str) -> ExperimentConfig:
    """``cfg`` with an agent preset (agent1..agent5: classifier, mode, episode length) on top."""
    raw = load_raw(preset)
    raw.pop("name", None)
    new = from_dict(ExperimentConfig, deep_merge(to_dict(cfg), raw))
    validate(new)
    return new
