"""Soft Actor-Critic agents (stable-baselines3) with the paper's settings, validation, checkpoints
that include the replay buffer, and resume.

Layout of one agent: ``agents/<name>/``
  ``config.yaml`` (the agent's resolved config), ``checkpoint/model.zip`` +
  ``checkpoint/replay_buffer.pkl`` + ``checkpoint/state.json`` (resume), ``best_model.zip`` (best
  validation), ``validation.csv``,
  ``training.json`` (steps, wall time, steps/s), ``tensorboard/``; beside the agents,
  ``agents/val_starts_<mode>.npz``: the fixed validation start poses of every agent of that mode.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from nbv.config import ExperimentConfig, save_config
from nbv.errors import ConfigError, DataError
from nbv.io import (
    atomic_save_npz,
    atomic_save_with,
    atomic_write_csv,
    atomic_write_json,
)
from nbv.seeding import make_rng


def agent_dir(run: Path, name: str) -> Path:
    return run / "agents" / name


def learning_starts(cfg: ExperimentConfig, n_classes: int) -> int:
    """Paper/code: 1000 x number of classes unless set."""
    return cfg.agent.learning_starts if cfg.agent.learning_starts >= 0 else 1000 * n_classes


def make_env_fn(
    cfg: ExperimentConfig, run: Path | None, seed: int, threads: int = 1, deferred: bool = False
) -> Callable[[], gym.Env]:
    """A picklable factory for one environment (for SubprocVecEnv workers too): monitored, or
    with its classification deferred to a :class:`~nbv.env.BatchedVecEnv` if ``deferred``."""

    def _init() -> gym.Env:
        import torch
        from stable_baselines3.common.monitor import Monitor

        from nbv.env import DeferredClassifier, NextBestViewEnv

        if threads > 0:
            torch.set_num_threads(threads)
        if deferred:
            env = NextBestViewEnv(cfg, classifier=DeferredClassifier(), threads=threads)
            env.begin_reset(seed=seed)  # seeds the env's generator; the vec env resets again
            return env
        env = NextBestViewEnv(cfg, run=run, threads=threads)
        env.reset(seed=seed)
        return Monitor(env)

    return _init


def vec_env_kind(cfg: ExperimentConfig) -> str:
    """``subprocess`` or ``batched`` (``agent.vec_env``; ``auto``: batched when the classifier
    runs on CUDA, where one batched forward costs about what one image costs)."""
    kind = cfg.agent.vec_env
    if kind == "auto":
        from nbv.classifier.predict import resolve_device

        kind = "batched" if resolve_device(cfg.classifier.device).type == "cuda" else "subprocess"
    return kind


def make_vec_env(cfg: ExperimentConfig, run: Path, seed: int) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    n = cfg.agent.n_envs
    # one torch thread everywhere: with 2, OpenMP threads wait on each other whenever the other
    # core is busy (a SAC step became >6x slower), and the [64, 64] MLP and a batch-1 CNN forward
    # gain little from a second thread anyway (docs/PERFORMANCE.md)
    if n > 1 and vec_env_kind(cfg) == "batched":
        from nbv.env import BatchedVecEnv
        from nbv.env.nbv_env import load_classifier

        fns = [make_env_fn(cfg, run, seed + 1000 * i, 1, deferred=True) for i in range(n)]
        return VecMonitor(BatchedVecEnv(fns, load_classifier(cfg, None, run, threads=1)))
    fns = [make_env_fn(cfg, run, seed + 1000 * i, threads=1) for i in range(n)]
    return SubprocVecEnv(fns, start_method="spawn") if n > 1 else DummyVecEnv(fns)


def validation_starts(cfg: ExperimentConfig, n_classes: int, path: Path) -> dict[str, np.ndarray]:
    """The fixed list of starts (object, pose), made once and saved at ``path``: the same file for
    every agent of a scene mode, so they are validated (and evaluated) from the same poses. The
    poses depend on the scene and ``cfg.seed`` only, not on the agent."""
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    from nbv.env import NextBestViewEnv

    class _Uniform:
        def predict_proba(self, images: np.ndarray) -> np.ndarray:
            return np.full((len(images), n_classes), 1.0 / n_classes)

    env = NextBestViewEnv(cfg, classifier=_Uniform())
    try:
        env.reset(seed=int(make_rng(cfg.seed, "validation").integers(2**31)))
        objects, poses = [], []
        for k in range(n_classes):
            for _ in range(cfg.agent.val_episodes_per_object):
                env.scene.set_object(k)
                objects.append(k)
                poses.append(env.start_pose())
    finally:
        env.close()
    out = {"object": np.array(objects), "pose": np.array(poses)}
    atomic_save_npz(path, out)
    return out


def run_validation(
    model: Any, env: Any, starts: dict[str, np.ndarray], steps: int
) -> tuple[float, np.ndarray]:
    """Paper: for each object, episodes of ``steps`` deterministic actions from the fixed starts;
    the mean confidence difference of the sequence, per object and overall."""
    n = int(starts["object"].max()) + 1
    per_object: list[list[float]] = [[] for _ in range(n)]
    for obj, pose in zip(starts["object"], starts["pose"], strict=True):
        obs, _ = env.reset(options={"object": int(obj), "pose": pose})
        cdiffs = []
        for _ in range(steps):
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            cdiffs.append(info["cdiff"])
            if terminated:
                break
        per_object[int(obj)].append(float(np.mean(cdiffs)))
    means = np.array([np.mean(v) for v in per_object])
    return float(means.mean()), means


def train_agent(
    cfg: ExperimentConfig, run: Path, name: str, log: Callable[[str], Any] = print
) -> dict[str, Any]:
    """Train (or resume) one agent; return the training summary."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    from nbv.env import NextBestViewEnv
    from nbv.evaluate.plots import validation_curves

    out = agent_dir(run, name)
    ckpt = out / "checkpoint"
    clf = run / "classifiers" / cfg.env.classifier / "best.pt"
    if not clf.exists():
        raise DataError(
            f"agent {name!r} needs classifier {cfg.env.classifier!r}, which is not trained in {str(run)!r}: "
            f"run `nbv classifier train --model {cfg.env.classifier} --run {run}` first"
        )
    init = None
    if cfg.agent.init_from:
        init = agent_dir(run, cfg.agent.init_from) / "best_model.zip"
        if not init.exists():
            raise DataError(
                f"agent {name!r} starts from agent {cfg.agent.init_from!r}, which is not trained in {str(run)!r}"
            )
    out.mkdir(parents=True, exist_ok=True)  # after the checks: a refused call writes nothing
    save_config(cfg, out / "config.yaml")
    a = cfg.agent
    torch.set_num_threads(1)
    vec = make_vec_env(cfg, run, cfg.seed)
    val_env = NextBestViewEnv(cfg, run=run, threads=1)
    n_classes = val_env.n_classes
    # one list per scene mode: every agent of the mode is validated from the same starts
    starts = validation_starts(cfg, n_classes, run / "agents" / f"val_starts_{cfg.scene.mode}.npz")
    state_path = ckpt / "state.json"
    state: dict[str, Any] = json.loads(state_path.read_text()) if state_path.exists() else {}
    rows: list[dict[str, Any]] = state.get("validation", [])
    kwargs: dict[str, Any] = dict(
        learning_rate=a.lr,
        buffer_size=a.buffer_size,
        learning_starts=learning_starts(cfg, n_classes),
        batch_size=a.batch_size,
        tau=a.tau,
        gamma=a.gamma,
        train_freq=a.train_freq,
        gradient_steps=a.gradient_steps,
        ent_coef=a.ent_coef if a.ent_coef.startswith("auto") else float(a.ent_coef),
        target_update_interval=a.target_update_interval,
        target_entropy=a.target_entropy if a.target_entropy == "auto" else float(a.target_entropy),
        policy_kwargs={"net_arch": list(a.net_arch), "activation_fn": torch.nn.ReLU},
        tensorboard_log=str(out / "tensorboard"),
        device=a.device,
        seed=cfg.seed,
        verbose=0,
    )
    if (ckpt / "model.zip").exists():
        try:
            model = SAC.load(
                ckpt / "model.zip",
                env=vec,
                device=a.device,
                tensorboard_log=str(out / "tensorboard"),
            )
            model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        except Exception as exc:
            raise DataError(
                f"agent checkpoint {str(ckpt)!r} is truncated or corrupted ({type(exc).__name__}); "
                "delete that folder to restart this agent"
            ) from None
        log(f"[{name}] resuming at step {model.num_timesteps}")
    else:
        model = SAC("MlpPolicy", vec, **kwargs)
        if init is not None:
            model.set_parameters(str(init), exact_match=True, device=model.device)
            log(f"[{name}] initialised from {init}")
    best = max((r["mean_cdiff"] for r in rows), default=-np.inf)
    t_start = time.perf_counter()
    steps_at_start = model.num_timesteps
    seconds_before = float(state.get("seconds", 0.0))

    def save_checkpoint() -> None:
        atomic_save_with(ckpt / "model.zip", lambda p: model.save(p))
        atomic_save_with(ckpt / "replay_buffer.pkl", lambda p: model.save_replay_buffer(p))
        seconds = seconds_before + time.perf_counter() - t_start
        atomic_write_json(
            state_path,
            {"num_timesteps": model.num_timesteps, "validation": rows, "seconds": seconds},
        )

    def validate() -> None:
        nonlocal best
        mean, per_object = run_validation(model, val_env, starts, a.val_steps)
        rows.append(
            {
                "step": model.num_timesteps,
                "mean_cdiff": mean,
                **{f"cdiff_{k}": float(v) for k, v in enumerate(per_object)},
            }
        )
        model.logger.record("validation/mean_cdiff", mean)
        atomic_write_csv(out / "validation.csv", rows)
        if mean > best:
            best = mean
            atomic_save_with(out / "best_model.zip", lambda p: model.save(p))
        log(
            f"[{name}] step {model.num_timesteps}: validation mean C_diff {mean:+.3f} (best {best:+.3f})"
        )

    class Hooks(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_val = (model.num_timesteps // a.val_every_steps + 1) * a.val_every_steps
            self.next_ckpt = (
                model.num_timesteps // a.checkpoint_every_steps + 1
            ) * a.checkpoint_every_steps
            from tqdm import tqdm

            self.bar = tqdm(
                total=a.total_steps,
                initial=model.num_timesteps,
                desc=f"agent {name}",
                unit="step",
                disable=None,
            )

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            if self.num_timesteps >= self.next_val:
                validate()
                self.next_val += a.val_every_steps
            if self.num_timesteps >= self.next_ckpt:
                save_checkpoint()
                self.next_ckpt += a.checkpoint_every_steps
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    remaining = a.total_steps - model.num_timesteps
    try:
        if remaining > 0:
            model.learn(
                remaining,
                callback=Hooks(),
                reset_num_timesteps=False,
                tb_log_name="sac",
                progress_bar=False,
            )
        if not rows or rows[-1]["step"] != model.num_timesteps:
            validate()
        save_checkpoint()
    finally:
        vec.close()
        val_env.close()
    seconds = seconds_before + time.perf_counter() - t_start
    summary = {
        "agent": name,
        "steps": int(model.num_timesteps),
        "seconds": round(seconds, 1),
        "steps_per_second_this_call": round(
            (model.num_timesteps - steps_at_start) / max(time.perf_counter() - t_start, 1e-9), 2
        ),
        "best_validation_mean_cdiff": best,
        "final_validation_mean_cdiff": rows[-1]["mean_cdiff"],
        "observation": cfg.env.observation,
        "mode": cfg.scene.mode,
        "classifier": cfg.env.classifier,
        "steps_per_episode": cfg.env.steps_per_episode,
        "n_envs": a.n_envs,
        "vec_env": vec_env_kind(cfg) if a.n_envs > 1 else "single",
    }
    atomic_write_json(out / "training.json", summary)
    validation_curves(run)
    return summary


def check_agent_name(name: str) -> None:
    from nbv.config import preset_names

    base = name.split("-")[0]
    if not base.startswith("agent") or base not in preset_names():
        raise ConfigError(
            f"--agent: invalid value {name!r} (allowed: agent1, agent2, agent3, agent4, agent5)"
        )
