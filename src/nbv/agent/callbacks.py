"""The agent's training hooks as stable-baselines3 callbacks: validation with best-model keeping,
resumable checkpoints (with the replay buffer) at episode boundaries, and a progress bar."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from nbv.agent.backend import save_model
from nbv.io import atomic_write_csv
from nbv.run import AgentFiles


def next_multiple(step: int, every: int) -> int:
    """The first multiple of ``every`` after ``step`` (when the next validation or checkpoint is due)."""
    return (step // every + 1) * every


class Validation(BaseCallback):
    """Every ``every`` steps: ``run_validation(model)`` runs the paper's validation
    (deterministic episodes from the fixed starts) and returns its numbers as a row (``mean_cdiff``
    and ``cdiff_<k>`` per object; ``fused_cdiff`` and ``fused_cdiff_<k>``, the fused decision's
    C_diff after the last step). Each row goes into ``validation.csv`` and TensorBoard; a new best
    ``row[key]`` (``mean_cdiff``, or ``fused_cdiff`` with ``agent.select_by``) saves the model as
    ``best_model.zip``.

    ``rows`` are the rows so far (a resumed run passes the checkpoint's); the list is shared with
    :class:`Checkpoints`, which stores it."""

    def __init__(
        self,
        run_validation: Callable[[Any], dict[str, float]],
        every: int,
        files: AgentFiles,
        rows: list[dict[str, Any]],
        log: Callable[[str], Any],
        key: str = "mean_cdiff",
    ) -> None:
        super().__init__()
        self.run_validation = run_validation
        self.every = every
        self.files = files
        self.rows = rows
        self.log = log
        self.key = key
        self.best = max((r.get(key, -np.inf) for r in rows), default=-np.inf)
        self.next_due = 0

    def _init_callback(self) -> None:
        self.next_due = next_multiple(self.model.num_timesteps, self.every)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_due:
            self.validate(self.model)
            self.next_due += self.every
        return True

    def validate(self, model: Any) -> None:
        """Validate ``model`` now (also after ``learn()``, for the final row)."""
        row = self.run_validation(model)
        self.rows.append({"step": model.num_timesteps, **row})
        if getattr(model, "_logger", None) is not None:  # no logger before learn() (resumed, done)
            for name, value in row.items():
                model.logger.record(_tensorboard_tag(name), float(value))
        atomic_write_csv(self.files.validation, self.rows)
        value = row[self.key]
        if value > self.best:
            self.best = value
            save_model(model, self.files.best)
        what = "mean C_diff" if self.key == "mean_cdiff" else "fused C_diff"
        self.log(
            f"[{self.files.dir.name}] step {model.num_timesteps}: validation {what} "
            f"{value:+.3f} (best {self.best:+.3f})"
        )


def _tensorboard_tag(column: str) -> str:
    """``mean_cdiff`` -> ``validation/mean_cdiff``; ``cdiff_3`` -> ``validation_per_object/
    cdiff_03`` (two digits: TensorBoard sorts the objects in order)."""
    prefix, _, k = column.rpartition("_")
    if not k.isdigit():
        return f"validation/{column}"
    return f"validation_per_object/{prefix}_{int(k):02d}"


class Checkpoints(BaseCallback):
    """A resumable checkpoint (``write(out, model, rows, seconds, at_starts)``) after a rollout's
    gradient steps, where a resumed ``learn()`` begins: the first such point on or after every
    ``every`` steps at which every env has just begun an episode (then the resume is exact). If
    episodes do not end together, it waits at most one episode per env and is then taken anyway.
    ``seconds()`` is the training wall time so far."""

    def __init__(
        self,
        write: Callable[[Path, Any, list[dict[str, Any]], float, bool], None],
        out: Path,
        every: int,
        steps_per_episode: int,
        rows: list[dict[str, Any]],
        seconds: Callable[[], float],
    ) -> None:
        super().__init__()
        self.write = write
        self.out = out
        self.every = every
        self.steps_per_episode = steps_per_episode
        self.rows = rows
        self.seconds = seconds
        self.next_due = 0
        self.at_starts = True  # learn() begins with every env at an episode's start

    def _init_callback(self) -> None:
        self.next_due = next_multiple(self.model.num_timesteps, self.every)

    def _on_step(self) -> bool:
        self.at_starts = bool(np.all(self.locals["dones"]))  # every env begins an episode
        return True

    def _on_rollout_start(self) -> None:
        due = self.num_timesteps >= self.next_due
        late = self.num_timesteps >= self.next_due + self.training_env.num_envs * (
            self.steps_per_episode
        )
        if due and (self.at_starts or late):
            self.save(self.model, self.at_starts)
            self.next_due = next_multiple(self.num_timesteps, self.every)

    def save(self, model: Any, at_starts: bool) -> None:
        """Write a checkpoint of ``model`` now (also after ``learn()``: the last one)."""
        self.write(self.out, model, self.rows, self.seconds(), at_starts)


class HParams(BaseCallback):
    """The run's settings as TensorBoard hyperparameters (the HPARAMS tab), with the validation
    mean C_diff as their metric, so that runs compare in TensorBoard."""

    def __init__(self, hparams: dict[str, Any]) -> None:
        super().__init__()
        self.hparams = {
            k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in hparams.items()
        }

    def _on_training_start(self) -> None:
        from stable_baselines3.common.logger import HParam

        metrics = {"validation/mean_cdiff": 0.0}  # a placeholder: the scalars fill it in
        self.logger.record(
            "hparams", HParam(self.hparams, metrics), exclude=("stdout", "log", "json", "csv")
        )

    def _on_step(self) -> bool:
        return True


class ProgressBar(BaseCallback):
    """A tqdm bar over the total steps (off when the output is not a terminal)."""

    def __init__(self, total: int, initial: int, desc: str) -> None:
        super().__init__()
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", disable=None)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()
