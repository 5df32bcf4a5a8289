"""Building environments: the one place an env, a vector of envs or the env's classifier is made
(the agents, the evaluation's start poses and the benchmark all come here)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError


def load_classifier(
    cfg: ExperimentConfig, classifier: Any, run: str | Path | None, threads: int
) -> Any:
    """``classifier`` if it is a model; else a Predictor for that checkpoint path, or for the
    run's ``classifiers/<env.classifier>/best.pt`` when None (device and inference path from ``cfg``)."""
    if classifier is not None and not isinstance(classifier, (str, Path)):
        if not hasattr(classifier, "predict_proba"):
            raise TypeError("classifier must have predict_proba(images) -> probabilities")
        return classifier
    from nbv.classifier import Predictor

    if classifier is None:
        if run is None:
            raise ConfigError(
                "env: give a classifier (a checkpoint path or a model) or the run folder that has one"
            )
        from nbv.run import RunLayout

        classifier = RunLayout(Path(run)).classifier(cfg.env.classifier).best
        if not Path(classifier).exists():
            raise DataError(
                f"env.classifier {cfg.env.classifier!r} is not trained in {str(run)!r} ({classifier} missing): "
                f"run `nbv classifier train --model {cfg.env.classifier} --run {run}` first"
            )
    return Predictor.from_checkpoint(
        classifier,
        device=cfg.classifier.device,
        inference=cfg.classifier.inference,
        threads=threads,
    )


def make_env_fn(
    cfg: ExperimentConfig,
    run: Path | None,
    seed: int,
    threads: int = 1,
    deferred: bool = False,
    classifier: Callable[[], Any] | None = None,
    monitor: bool = True,
) -> Callable[[], Any]:
    """A picklable factory for one environment (for SubprocVecEnv workers too), reset with
    ``seed``. Its classifier is the run's checkpoint, or what ``classifier()`` makes (a picklable
    factory, called in the worker); with ``deferred`` its classification is left to a
    :class:`~nbv.env.BatchedVecEnv`. ``monitor``: wrapped in SB3's Monitor (episode statistics)."""

    def _init() -> Any:
        import torch
        from stable_baselines3.common.monitor import Monitor

        from nbv.env import DeferredClassifier, NextBestViewEnv

        if threads > 0:
            torch.set_num_threads(threads)
        if deferred:
            env = NextBestViewEnv(cfg, classifier=DeferredClassifier(), threads=threads)
            env.begin_reset(seed=seed)  # seeds the env's generator; the vec env resets again
            return env
        model = classifier() if classifier is not None else None
        env = NextBestViewEnv(cfg, run=run, classifier=model, threads=threads)
        env.reset(seed=seed)
        return Monitor(env) if monitor else env

    return _init


def vec_env_kind(cfg: ExperimentConfig) -> str:
    """``subprocess`` or ``batched`` (``agent.vec_env``; ``auto``: batched when the classifier
    runs on CUDA, where one batched forward costs about what one image costs)."""
    kind = cfg.agent.vec_env
    if kind == "auto":
        from nbv.classifier.predict import resolve_device

        kind = "batched" if resolve_device(cfg.classifier.device).type == "cuda" else "subprocess"
    return kind


def make_vec_env(
    cfg: ExperimentConfig,
    run: Path | None,
    seed: int,
    n: int | None = None,
    kind: str | None = None,
    classifier: Callable[[], Any] | None = None,
    monitor: bool = True,
) -> Any:
    """``n`` envs (default ``agent.n_envs``), env i seeded ``seed + 1000 i``: one DummyVecEnv env,
    or subprocesses, or a BatchedVecEnv (``kind``, default :func:`vec_env_kind`). ``classifier``
    and ``monitor`` as in :func:`make_env_fn`."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    n = n or cfg.agent.n_envs
    kind = kind or vec_env_kind(cfg)
    seeds = [seed + 1000 * i for i in range(n)]
    # one torch thread everywhere: with 2, OpenMP threads wait on each other whenever the other
    # core is busy (a SAC step became >6x slower), and the [64, 64] MLP and a batch-1 CNN forward
    # gain little from a second thread anyway (docs/PERFORMANCE.md)
    if n > 1 and kind == "batched":
        from nbv.env import BatchedVecEnv

        fns = [make_env_fn(cfg, run, s, 1, deferred=True) for s in seeds]
        model = classifier() if classifier else load_classifier(cfg, None, run, threads=1)
        vec = BatchedVecEnv(fns, model)
        return VecMonitor(vec) if monitor else vec
    fns = [make_env_fn(cfg, run, s, 1, classifier=classifier, monitor=monitor) for s in seeds]
    return SubprocVecEnv(fns, start_method="spawn") if n > 1 else DummyVecEnv(fns)
