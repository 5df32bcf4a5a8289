"""A vector env that renders in worker processes and classifies all their views in one batch.

With :class:`~stable_baselines3.common.vec_env.SubprocVecEnv` every worker holds its own copy of
the classifier and runs it at batch 1 (on a GPU: one CUDA context per worker, and n tiny
forwards). :class:`BatchedVecEnv` keeps SB3's worker processes and protocol but drives the envs
through their two-phase API (:meth:`NextBestViewEnv.begin_step` / ``end_step``): the workers move
the arm and render in parallel, this process runs **one** batched forward for the views that
changed, and the workers finish the step (reward, observation) with those probabilities.

Same results as SubprocVecEnv for the same seeds and actions, up to the float rounding of a
batched forward (a test checks it on the CPU). Measured on a
2-core CPU it is not faster there (docs/PERFORMANCE.md): the forward then runs in series with the
renders instead of beside them. It is meant for a GPU, where a batch of n costs about what one
image costs; ``agent.vec_env: auto`` picks it when the classifier runs on CUDA.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from nbv.env.nbv_env import ProbabilityModel


class DeferredClassifier:
    """The classifier of an env whose views a :class:`BatchedVecEnv` classifies."""

    def predict_proba(self, images_uint8_nhwc: np.ndarray) -> np.ndarray:
        raise RuntimeError(
            "this environment's views are classified by its BatchedVecEnv: call "
            "begin_step()/end_step() (or use the vector env), not step()"
        )


class BatchedVecEnv(SubprocVecEnv):
    """SubprocVecEnv whose envs' views are classified here, in one batch per step.

    Args:
        env_fns: factories of :class:`~nbv.env.NextBestViewEnv` (unwrapped, or wrapped in
            wrappers that do not need to see each step: add episode statistics with
            :class:`~stable_baselines3.common.vec_env.VecMonitor` around this vector env),
            built with ``classifier=DeferredClassifier()``.
        classifier: the model, in this process, that gives all envs their probabilities.
        start_method: multiprocessing start method (``spawn`` is safe with torch and PyBullet).
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        classifier: ProbabilityModel,
        start_method: str | None = "spawn",
    ) -> None:
        super().__init__(list(env_fns), start_method=start_method)
        self.classifier = classifier

    # ------------------------------------------------------------------ helpers
    def _call(self, indices: Sequence[int], method: str, args: Sequence[Any]) -> list[Any]:
        """Call ``method(*args[k], **kwargs[k])`` on the envs ``indices`` at once; their replies."""
        for i, a in zip(indices, args, strict=True):
            positional, keywords = a
            self.remotes[i].send(("env_method", (method, positional, keywords)))
        return [self.remotes[i].recv() for i in indices]

    def _probabilities(self, images: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
        """One batched forward for the images that are not None."""
        todo = [k for k, im in enumerate(images) if im is not None]
        batch = [im for im in images if im is not None]
        out: list[np.ndarray | None] = [None] * len(images)
        if batch:
            probs = self.classifier.predict_proba(np.stack(batch))
            for row, k in enumerate(todo):
                out[k] = probs[row]
        return out

    def _reset_envs(
        self, indices: Sequence[int], explicit: bool
    ) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
        """Reset the envs ``indices``; with the seeds and options set for an ``explicit``
        :meth:`reset`, or none (an auto-reset after an episode's end continues the env's RNG)."""
        args = []
        for i in indices:
            kw: dict[str, Any] = {}
            if explicit:
                kw["seed"] = self._seeds[i]
                if self._options[i]:
                    kw["options"] = self._options[i]
            args.append(((), kw))
        images = self._call(indices, "begin_reset", args)
        probs = self._probabilities(images)
        results = self._call(indices, "end_reset", [((p,), {}) for p in probs])
        obs = [r[0] for r in results]
        infos = [r[1] for r in results]
        return obs, infos

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> VecEnvObs:
        indices = list(range(self.num_envs))
        obs, infos = self._reset_envs(indices, explicit=True)
        self.reset_infos = infos
        self._reset_seeds()
        self._reset_options()
        return np.stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        indices = range(self.num_envs)
        for i in indices:
            self.remotes[i].send(("env_method", ("begin_step", (actions[i],), {})))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        indices = list(range(self.num_envs))
        images = [self.remotes[i].recv() for i in indices]
        # every worker has answered: if the forward below fails, close() must not wait for them
        self.waiting = False
        probs = self._probabilities(images)
        results = self._call(indices, "end_step", [((p,), {}) for p in probs])
        obs = [r[0] for r in results]
        rewards = np.array([r[1] for r in results])
        dones = np.array([r[2] or r[3] for r in results], dtype=bool)
        infos: list[dict[str, Any]] = []
        for _, _, terminated, truncated, info in results:
            info["TimeLimit.truncated"] = bool(truncated and not terminated)
            infos.append(info)
        finished = [i for i in indices if dones[i]]
        if finished:
            # SB3's convention: the terminal observation goes into info, obs is the next start
            for i in finished:
                infos[i]["terminal_observation"] = obs[i]
            new_obs, new_infos = self._reset_envs(finished, explicit=False)
            for i, o, inf in zip(finished, new_obs, new_infos, strict=True):
                obs[i] = o
                self.reset_infos[i] = inf
        return np.stack(obs), rewards, dones, infos


class OverlappedVecEnv(VecEnvWrapper):
    """Runs ``during_step()`` (set by :class:`nbv.agent.overlap.OverlappedSAC`) between sending the actions to the
    workers and collecting their results. ``venv`` must step in other processes (a
    SubprocVecEnv or BatchedVecEnv), else nothing overlaps."""

    def __init__(self, venv: VecEnv, during_step: Callable[[], Any] | None = None) -> None:
        super().__init__(venv)
        self.during_step = during_step

    def reset(self) -> VecEnvObs:
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(actions)
        if self.during_step is not None:
            self.during_step()

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()
