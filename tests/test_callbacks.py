"""The agent's training callbacks on a stand-in model: when they fire and what they keep."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from nbv.agent.callbacks import Checkpoints, Validation, next_multiple
from nbv.run import AgentFiles


class _Model:
    """What the callbacks use of an SB3 model: the step counter, save(), an env and a logger."""

    def __init__(self, num_envs: int = 1) -> None:
        self.num_timesteps = 0
        self.logger = SimpleNamespace(record=lambda *a, **k: None)
        self._logger = self.logger
        self.env = SimpleNamespace(num_envs=num_envs)

    def get_env(self) -> Any:
        return self.env

    def save(self, path: str) -> None:
        Path(path).write_text(str(self.num_timesteps))


def _drive(callback: Any, model: _Model, steps: int, dones: Any) -> None:
    """SB3's order with train_freq 1: a rollout start, then one env step, per step."""
    callback.init_callback(model)
    for step in range(1, steps + 1):
        callback.on_rollout_start()
        model.num_timesteps = step
        callback.update_locals({"dones": np.array([dones(step)])})
        callback.on_step()


def test_validation_runs_every_n_steps_and_keeps_the_best_model(tmp_path: Path):
    scores = {10: 0.1, 20: 0.3, 30: 0.2}
    files = AgentFiles(tmp_path)
    logged: list[str] = []
    model = _Model()

    def run(m: _Model) -> dict[str, float]:
        v = scores[m.num_timesteps]
        return {"mean_cdiff": v, "cdiff_0": v, "cdiff_1": v, "fused_cdiff": 1 - v}

    val = Validation(run, 10, files, [], logged.append)
    _drive(val, model, 35, lambda s: False)
    with files.validation.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [10, 20, 30]
    assert [float(r["cdiff_1"]) for r in rows] == [0.1, 0.3, 0.2]
    assert files.best.read_text() == "20" and val.best == 0.3  # 30 was worse: not saved
    assert len(logged) == 3 and "best +0.300" in logged[-1]


def test_the_best_model_is_picked_by_the_key_it_is_given(tmp_path: Path):
    """agent.select_by=fused_cdiff: the row with the best fused C_diff keeps the model."""
    scores = {10: (0.1, 0.5), 20: (0.3, 0.2), 30: (0.2, 0.4)}
    files = AgentFiles(tmp_path)
    logged: list[str] = []
    val = Validation(
        lambda m: dict(zip(("mean_cdiff", "fused_cdiff"), scores[m.num_timesteps], strict=True)),
        10,
        files,
        [],
        logged.append,
        key="fused_cdiff",
    )
    _drive(val, _Model(), 35, lambda s: False)
    assert files.best.read_text() == "10" and val.best == 0.5
    assert "validation fused C_diff +0.400 (best +0.500)" in logged[-1]


def test_a_resumed_validation_remembers_its_best(tmp_path: Path):
    val = Validation(
        lambda m: {"mean_cdiff": 0.2, "cdiff_0": 0.2},
        10,
        AgentFiles(tmp_path),
        [{"step": 40, "mean_cdiff": 0.5, "cdiff_0": 0.5}],
        print,
    )
    model = _Model()
    model.num_timesteps = 40
    _drive(val, model, 0, lambda s: False)
    assert val.next_due == 50
    val.validate(model)
    assert not AgentFiles(tmp_path).best.exists()  # 0.2 is below the 0.5 it had


def _checkpoints_taken(tmp_path: Path, steps: int, dones: Any) -> list[tuple[int, bool]]:
    """(step, at episode starts) of each checkpoint taken, every 10 steps, 4-step episodes."""
    written: list[tuple[int, bool]] = []
    ckpt = Checkpoints(
        lambda out, m, rows, s, at: written.append((m.num_timesteps, at)),
        tmp_path,
        every=10,
        steps_per_episode=4,
        rows=[],
        seconds=lambda: 0.0,
    )
    _drive(ckpt, _Model(), steps, dones)
    return written


def test_checkpoints_wait_for_an_episode_boundary(tmp_path: Path):
    # episodes end at steps 12, 24, ...: due at 10, taken at the rollout start after step 12
    assert _checkpoints_taken(tmp_path, 30, lambda s: s % 12 == 0) == [(12, True), (24, True)]


def test_checkpoints_are_taken_anyway_one_episode_late(tmp_path: Path):
    # no episode ever ends: due at 10, taken at 10 + 4 steps, marked not exact
    assert _checkpoints_taken(tmp_path, 20, lambda s: False) == [(14, False)]


def test_next_multiple():
    assert [next_multiple(s, 10) for s in (0, 9, 10, 11)] == [10, 10, 20, 20]
