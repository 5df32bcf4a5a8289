"""Wrappers for the ecosystem's evaluation tools."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from nbv.errors import DataError


class ReplayStarts(gym.Wrapper):
    """Each ``reset`` starts the next saved episode start (object, pose) in order, so that SB3's
    ``evaluate_policy`` / ``EvalCallback`` evaluate on the very starts of ``nbv evaluate``
    (``eval/starts_<mode>.npz``) or of the validation (``agents/val_starts_<mode>.npz``), and two
    evaluations of one model give one score.

    ``starts``: such a file, or a dict with ``object`` (E,) and ``pose`` (E, 7). ``reset(seed=...)``
    begins the list again; after the last start it begins again too. With
    ``n_eval_episodes=n_starts`` every call evaluates each start once (a vector env's automatic
    reset after the last episode takes the next start, so a second call begins one start on:
    the same starts, in a rotated order).
    """

    def __init__(self, env: gym.Env, starts: str | Path | dict[str, np.ndarray]) -> None:
        super().__init__(env)
        if isinstance(starts, (str, Path)):
            path = Path(starts)
            try:
                with np.load(path) as z:
                    starts = {"object": z["object"], "pose": z["pose"]}
            except (OSError, KeyError, ValueError) as exc:
                raise DataError(
                    f"episode starts {str(path)!r} cannot be read ({exc}); they are written by "
                    "`nbv agent train` (val_starts) and `nbv evaluate` (starts)"
                ) from None
        self.objects = np.asarray(starts["object"], dtype=np.int64).reshape(-1)
        self.poses = np.asarray(starts["pose"], dtype=np.float64).reshape(len(self.objects), 7)
        if not len(self.objects):
            raise DataError("episode starts: the list is empty")
        self._next = 0

    @property
    def n_starts(self) -> int:
        return len(self.objects)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._next = 0
        i = self._next % self.n_starts
        self._next += 1
        start = {"object": int(self.objects[i]), "pose": self.poses[i]}
        return self.env.reset(seed=seed, options={**start, **(options or {})})
