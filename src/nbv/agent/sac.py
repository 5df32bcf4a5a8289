"""Soft Actor-Critic agents (stable-baselines3's, or SBX's with ``agent.backend: sbx``:
:mod:`nbv.agent.backend`) with the paper's settings, validation, checkpoints that include the
replay buffer, and resume.

Layout of one agent: ``agents/<name>/``
  ``config.yaml`` (the agent's resolved config), ``checkpoints/step_<N>/`` with ``model.zip`` and
  ``replay_buffer.npz`` (plain arrays: loading it cannot run code), ``checkpoint.json`` (the
  commit point of a checkpoint: its step, folder, file hashes, validation rows, wall time; written
  last, so a crash between files leaves the previous complete checkpoint in charge),
  ``best_model.zip`` (best validation), ``validation.csv``,
  ``training.json`` (steps, wall time, steps/s), ``tensorboard/``; beside the agents,
  ``agents/val_starts_<mode>.npz``: the fixed validation start poses of every agent of that mode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from nbv import paper
from nbv.agent.checkpoint import (
    CHECKPOINT,
    flush,
    load_replay_buffer,
    read_checkpoint,
    restore_generators,
    write_checkpoint,
)
from nbv.agent.validation import run_validation, validate_random_views, validation_starts
from nbv.config import ExperimentConfig, save_config, selection_metric
from nbv.env.factory import make_vec_env, vec_env_kind
from nbv.errors import DataError
from nbv.io import (
    file_sha256,
)
from nbv.results import SELECTION_COLUMN, TrainingSummary
from nbv.run import AgentFiles, RunLayout


def learning_starts(cfg: ExperimentConfig, n_classes: int) -> int:
    """Paper/code: 1000 x number of classes unless set."""
    return (
        cfg.agent.learning_starts
        if cfg.agent.learning_starts >= 0
        else paper.SAC.learning_starts_per_class * n_classes
    )


def hparams(cfg: ExperimentConfig) -> dict[str, Any]:
    """What an agent's run is, for TensorBoard's hyperparameter view."""
    e, a = cfg.env, cfg.agent
    return {
        "preset": cfg.name,
        "seed": cfg.seed,
        "mode": cfg.scene.mode,
        "classifier": e.classifier,
        "observation": e.observation,
        "fuse_probabilities": e.fuse_probabilities,
        "step_features": e.step_features,
        "unreachable": e.unreachable,
        "reward": e.reward,
        "steps_per_episode": e.steps_per_episode,
        "image_size_px": cfg.scene.camera.size_px,
        "view": cfg.scene.camera.view,
        "total_steps": a.total_steps,
        "lr": a.lr,
        "batch_size": a.batch_size,
        "gamma": a.gamma,
        "tau": a.tau,
        "buffer_size": a.buffer_size,
        "net_arch": str(list(a.net_arch)),
        "n_envs": a.n_envs,
        "overlap": a.overlap,
        "backend": a.backend,
        "algorithm": a.algorithm,
        "init_from": a.init_from or "-",
        "init_ent_coef": a.init_ent_coef if a.init_from else "-",
    }


def train(
    cfg: ExperimentConfig, run: Path, name: str, log: Callable[[str], Any] = print
) -> TrainingSummary:
    """Train (or resume) one agent; return the training summary."""
    import torch
    from stable_baselines3.common.callbacks import CallbackList

    from nbv.agent.backend import algo_class
    from nbv.agent.callbacks import Checkpoints, HParams, ProgressBar, Validation
    from nbv.env import NextBestViewEnv

    layout = RunLayout(run)
    files = layout.agent(name)
    init = _check_inputs(cfg, layout, name)
    finished = _finished(files.dir, cfg)
    if finished is not None:  # nothing to load (no pickle of SB3's is read for a done agent)
        log(f"[{name}] already trained ({finished.steps} steps)")
        return finished
    state = read_checkpoint(files.dir)  # checked before any env or file is made
    # the algorithm's library installed, or a one-line error before anything is written
    algo_class(cfg.agent.backend, False, cfg.agent.algorithm)
    files.dir.mkdir(parents=True, exist_ok=True)  # after the checks: a refused call writes nothing
    save_config(cfg, files.config)
    a = cfg.agent
    torch.set_num_threads(1)
    vec = make_vec_env(cfg, run, cfg.seed)
    val_env = NextBestViewEnv(cfg, run=run, threads=1)
    # one list per scene mode: every agent of the mode is validated from the same starts
    starts = validation_starts(cfg, val_env.n_classes, layout.validation_starts(cfg.scene.mode))
    rows: list[dict[str, Any]] = state["validation"] if state else []
    if not files.validation_random.exists() and cfg.env.action_mode == "absolute":
        validate_random_views(cfg, run, starts, files)
    model = _load_or_create(cfg, files, vec, val_env.n_classes, state, init, log)
    t_start, steps_at_start = time.perf_counter(), model.num_timesteps
    seconds_before = float(state["seconds"]) if state else 0.0
    validation = Validation(
        lambda m: run_validation(m, val_env, starts, a.val_steps),
        a.val_every_steps,
        files,
        rows,
        log,
        key=SELECTION_COLUMN[selection_metric(cfg)],
    )
    checkpoints = Checkpoints(
        write_checkpoint,
        files.dir,
        a.checkpoint_every_steps,
        cfg.env.steps_per_episode,
        rows,
        lambda: seconds_before + time.perf_counter() - t_start,
    )
    try:
        if a.total_steps > model.num_timesteps:
            bar = ProgressBar(a.total_steps, model.num_timesteps, f"agent {name}")
            model.learn(
                a.total_steps - model.num_timesteps,
                callback=CallbackList([bar, HParams(hparams(cfg)), validation, checkpoints]),
                reset_num_timesteps=False,
                tb_log_name="sac",
                progress_bar=False,
            )
            flush(model)  # the last step's update, deferred with agent.overlap
        if not rows or rows[-1]["step"] != model.num_timesteps:
            validation.validate(model)
        checkpoints.save(model, at_starts=False)  # the last one: nothing resumes from it
    finally:
        vec.close()
        val_env.close()
    wall = time.perf_counter() - t_start
    # the row best_model.zip was saved at (the first with the best value, as the callback keeps)
    best_row = next(r for r in rows if r.get(validation.key) == validation.best)
    summary = TrainingSummary(
        agent=name,
        steps=int(model.num_timesteps),
        seconds=round(seconds_before + wall, 1),
        steps_per_second_this_call=round(
            (model.num_timesteps - steps_at_start) / max(wall, 1e-9), 2
        ),
        best_validation_mean_cdiff=best_row["mean_cdiff"],
        final_validation_mean_cdiff=rows[-1]["mean_cdiff"],
        select_by=selection_metric(cfg),
        best_validation_fused_cdiff=best_row.get("fused_cdiff"),
        final_validation_fused_cdiff=rows[-1].get("fused_cdiff"),
        observation=cfg.env.observation,
        mode=cfg.scene.mode,
        classifier=cfg.env.classifier,
        steps_per_episode=cfg.env.steps_per_episode,
        n_envs=a.n_envs,
        vec_env=vec_env_kind(cfg) if a.n_envs > 1 or a.overlap else "single",
        overlap=a.overlap,
        backend=a.backend,
        algorithm=a.algorithm,
        validation_sha256=file_sha256(files.validation),
    )
    summary.to_json(files.training)
    return summary


def _check_inputs(cfg: ExperimentConfig, layout: RunLayout, name: str) -> Path | None:
    """The agent's classifier must be trained, and the agent it starts from (returned)."""
    if not layout.classifier(cfg.env.classifier).best.exists():
        raise DataError(
            f"agent {name!r} needs classifier {cfg.env.classifier!r}, which is not trained in "
            f"{str(layout.root)!r}: run `nbv classifier train --model {cfg.env.classifier} --run "
            f"{layout.root}` first"
        )
    if not cfg.agent.init_from:
        return None
    init = layout.agent(cfg.agent.init_from).best
    if not init.exists():
        raise DataError(
            f"agent {name!r} starts from agent {cfg.agent.init_from!r}, which is not trained in "
            f"{str(layout.root)!r}"
        )
    return init


def sac_kwargs(cfg: ExperimentConfig, n_classes: int, tensorboard: Path) -> dict[str, Any]:
    """stable-baselines3 SAC's arguments from ``agent.*`` (the paper's settings by default)."""
    import torch

    a = cfg.agent
    return dict(
        learning_rate=a.lr,
        buffer_size=a.buffer_size,
        learning_starts=learning_starts(cfg, n_classes),
        batch_size=a.batch_size,
        tau=a.tau,
        gamma=a.gamma,
        train_freq=a.train_freq,
        # per env step, as the paper's one update per transition: with n_envs envs a call
        # collects n_envs transitions, so it makes n_envs x gradient_steps updates
        gradient_steps=a.gradient_steps * a.n_envs,
        ent_coef=a.ent_coef if a.ent_coef.startswith("auto") else float(a.ent_coef),
        target_update_interval=a.target_update_interval,
        target_entropy=a.target_entropy if a.target_entropy == "auto" else float(a.target_entropy),
        policy_kwargs={"net_arch": list(a.net_arch), "activation_fn": torch.nn.ReLU},
        tensorboard_log=str(tensorboard),
        device=a.device,
        seed=cfg.seed,
        verbose=0,
    )


def _load_or_create(
    cfg: ExperimentConfig,
    files: AgentFiles,
    vec: Any,
    n_classes: int,
    state: dict[str, Any] | None,
    init: Path | None,
    log: Callable[[str], Any],
) -> Any:
    """The model of the last checkpoint with its replay buffer and generators (``state``), or a
    new SAC (of ``agent.backend``), started from ``init``'s weights if given."""
    from nbv.agent import backend

    name = files.dir.name
    kwargs = sac_kwargs(cfg, n_classes, files.tensorboard)
    if state is None:
        model = backend.make_model(cfg, vec, kwargs)
        if init is not None:
            backend.initialise_from(
                model,
                init,
                f"retrain {cfg.agent.init_from!r} or set agent.init_from=''",
                keep_ent_coef=cfg.agent.init_ent_coef == "keep",
            )
            log(f"[{name}] initialised from {init}")
        return model
    folder = files.dir / state["folder"]
    model = backend.load_for_training(
        cfg,
        folder / "model.zip",
        vec,
        kwargs,
        f"delete {str(files.dir / CHECKPOINT)!r} to restart this agent",
    )
    load_replay_buffer(model.replay_buffer, folder / "replay_buffer.npz")
    exact = restore_generators(model, vec, folder / "generators.json")
    log(
        f"[{name}] resuming at step {model.num_timesteps}"
        + ("" if exact else " (its episodes in progress start again: not bit-identical)")
    )
    return model


def finished_training(cfg: ExperimentConfig, run: Path, name: str) -> TrainingSummary | None:
    """The training summary of agent ``name`` in ``run`` if it has reached
    ``agent.total_steps`` (else None)."""
    return _finished(RunLayout(run).agent(name).dir, cfg)


def _finished(out: Path, cfg: ExperimentConfig) -> TrainingSummary | None:
    """The training summary of an agent that has reached ``agent.total_steps`` (else None)."""
    files = AgentFiles(out)
    if not files.training.exists() or not files.best.exists():
        return None
    summary = TrainingSummary.load(files.training)
    return summary if summary.steps >= cfg.agent.total_steps else None
