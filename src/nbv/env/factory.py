"""Building environments: the one place an env, a vector of envs or the env's classifier is made
(the agents, the evaluation's start poses and the benchmark all come here)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError
from nbv.seeding import derived_seed


def make_env(run: str | Path, agent: str | None = None, **kwargs: Any) -> Any:
    """The env of a run (its own config) or, with ``agent``, the env that agent was trained in
    (``agents/<agent>/config.yaml``: its scene mode, classifier, observation, image size);
    ``kwargs`` go to :class:`~nbv.env.NextBestViewEnv` (``render_mode``, ``overrides``, ...)."""
    from nbv.env import NextBestViewEnv

    return NextBestViewEnv(run=run, agent=agent, **kwargs)


def resolve_env_config(
    config: ExperimentConfig | str | None,
    run: str | Path | None,
    agent: str | None,
    overrides: Sequence[str] = (),
) -> ExperimentConfig:
    """The env's config: an agent's own (``agents/<agent>/config.yaml``: the env it was trained
    in), else ``config``, else the run's ``config.yaml`` (as every CLI command), else ``quick``;
    with ``overrides`` on top."""
    from nbv.config import load_config, load_stored, with_overrides
    from nbv.run import RunLayout

    if agent is not None:
        if run is None:
            raise ConfigError("env: agent= needs run=, the run folder the agent was trained in")
        if config is not None:
            raise ConfigError(
                "env: give config= or agent=, not both (an agent's env is made with its own config)"
            )
        path = RunLayout(Path(run)).agent(agent).config
        if not path.is_file():
            raise ConfigError(
                f"env: agent {agent!r} has no config in {str(run)!r} ({path} is missing): "
                f"train it first (`nbv agent train --agent {agent} --run {run}`)"
            )
        return load_stored(path, overrides)
    if isinstance(config, ExperimentConfig):
        return with_overrides(config, *overrides) if overrides else config
    if config is None:
        stored = RunLayout(Path(run)).config if run is not None else None
        config = str(stored) if stored is not None and stored.is_file() else "quick"
    return load_config(config, overrides)


def check_classifier_fits(
    cfg: ExperimentConfig,
    classifier: Any,
    object_names: Sequence[str],
    run: str | Path | None,
    given: Any,
) -> None:
    """Refuse a classifier trained on other images than the env makes: its image size (a
    checkpoint stores it), its classes, and for the run's own classifier (``given`` None) the
    view and window of the run's image sets."""
    what = f"the classifier ({given})" if isinstance(given, (str, Path)) else "the classifier"
    if given is None and run is not None:
        what = f"the run's classifier {cfg.env.classifier!r}"
    n = getattr(classifier, "n_classes", None)
    if n is not None and n != len(object_names):
        raise ConfigError(
            f"scene.objects: {len(object_names)} objects, but {what} has {n} classes; use the "
            "run's config (leave out config=, or agent=NAME) or a classifier of this object set"
        )
    names = getattr(classifier, "class_names", None)
    if (
        names
        and not all(c.startswith("class_") for c in names)
        and list(names) != list(object_names)
    ):
        raise ConfigError(
            f"scene.objects: the objects {list(object_names)[:3]}... are not the classes of "
            f"{what} ({list(names)[:3]}...)"
        )
    size = getattr(classifier, "image_size_px", None)
    if size is not None and size != cfg.scene.camera.size_px:
        raise ConfigError(
            f"scene.camera.size_px: {cfg.scene.camera.size_px} px, but {what} was trained on "
            f"{size} px images; use the run's config or set scene.camera.size_px={size}"
        )
    if given is None and run is not None:
        from nbv.config import view_words
        from nbv.results import ImageSetManifest
        from nbv.run import RunLayout

        path = RunLayout(Path(run)).manifest
        if path.is_file():
            m = ImageSetManifest.load(path)
            cam = cfg.scene.camera
            if (m.view, m.window_m) != (cam.view, cam.window_used_m):
                raise ConfigError(
                    f"scene.camera.view: the env renders the {view_words(cam.view, cam.window_used_m)}, "
                    f"but {what} was trained on the {view_words(m.view, m.window_m)}; use the "
                    "run's config"
                )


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
    index: int = 0,
) -> Callable[[], Any]:
    """A picklable factory for one environment (for SubprocVecEnv workers too), reset with
    ``seed``. Its classifier is the run's checkpoint, or what ``classifier()`` makes (a picklable
    factory, called in the worker); with ``deferred`` its classification is left to a
    :class:`~nbv.env.BatchedVecEnv`. ``monitor``: wrapped in SB3's Monitor (episode statistics).
    ``index``: the env's index in its vector (its object cycle starts that many objects on)."""

    def _init() -> Any:
        import torch
        from stable_baselines3.common.monitor import Monitor

        from nbv.env import DeferredClassifier, NextBestViewEnv

        if threads > 0:
            torch.set_num_threads(threads)
        if deferred:
            env = NextBestViewEnv(
                cfg, classifier=DeferredClassifier(), threads=threads, env_index=index
            )
            env.begin_reset(seed=seed)  # seeds the env's generator; the vec env resets again
            return env
        model = classifier() if classifier is not None else None
        env = NextBestViewEnv(cfg, run=run, classifier=model, threads=threads, env_index=index)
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
    or subprocesses (``n > 1`` or ``agent.overlap``), or a BatchedVecEnv (``kind``, default
    :func:`vec_env_kind`); with ``agent.overlap`` in an :class:`~nbv.env.vec.
    OverlappedVecEnv`. ``classifier`` and ``monitor`` as in :func:`make_env_fn`."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    n = n or cfg.agent.n_envs
    kind = kind or vec_env_kind(cfg)
    # agent.overlap: the env steps in a worker while this process updates, even with one env
    subprocess = n > 1 or cfg.agent.overlap
    seeds = [derived_seed(seed, "vec_env", i) for i in range(n)]
    # one torch thread everywhere: with 2, OpenMP threads wait on each other whenever the other
    # core is busy (a SAC step became >6x slower), and the [64, 64] MLP and a batch-1 CNN forward
    # gain little from a second thread anyway (docs/PERFORMANCE.md)
    vec: Any
    if subprocess and kind == "batched":
        from nbv.env import BatchedVecEnv

        fns = [make_env_fn(cfg, run, s, 1, deferred=True, index=i) for i, s in enumerate(seeds)]
        from nbv.objects import ObjectSet

        model = classifier() if classifier else load_classifier(cfg, None, run, threads=1)
        # the workers' envs have no model of their own: check the batched one here
        names = ObjectSet.from_config(cfg.scene.objects).names
        check_classifier_fits(cfg, model, names, run, None if classifier is None else model)
        vec = BatchedVecEnv(fns, model)
        vec = VecMonitor(vec) if monitor else vec
    else:
        fns = [
            make_env_fn(cfg, run, s, 1, classifier=classifier, monitor=monitor, index=i)
            for i, s in enumerate(seeds)
        ]
        vec = SubprocVecEnv(fns, start_method="spawn") if subprocess else DummyVecEnv(fns)
    if cfg.agent.overlap:  # its OverlappedSAC runs the updates while the workers step
        from nbv.env.vec import OverlappedVecEnv

        vec = OverlappedVecEnv(vec)
    return vec
