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

import numpy as np

from nbv import paper
from nbv.agent.backend import save_model
from nbv.config import ExperimentConfig, save_config, selection_metric
from nbv.env.factory import make_vec_env, vec_env_kind
from nbv.errors import ConfigError, DataError
from nbv.io import (
    atomic_save_npz,
    atomic_write_json,
    file_sha256,
    read_json,
    read_npz,
)
from nbv.results import SELECTION_COLUMN, TrainingSummary
from nbv.run import AgentFiles, RunLayout
from nbv.seeding import derived_seed, make_rng


def learning_starts(cfg: ExperimentConfig, n_classes: int) -> int:
    """Paper/code: 1000 x number of classes unless set."""
    return (
        cfg.agent.learning_starts
        if cfg.agent.learning_starts >= 0
        else paper.SAC.learning_starts_per_class * n_classes
    )


def validation_starts(cfg: ExperimentConfig, n_classes: int, path: Path) -> dict[str, np.ndarray]:
    """The fixed list of starts (object, pose), made once and saved at ``path``: the same file for
    every agent of a scene mode, so they are validated (and evaluated) from the same poses. The
    poses depend on the scene and ``cfg.seed`` only, not on the agent."""
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            if out["object"].shape[0] != out["pose"].shape[0] or out["pose"].shape[1:] != (7,):
                raise ValueError("object and pose lists disagree")
            return out
        except Exception as exc:
            raise DataError(
                f"start poses {str(path)!r} are damaged ({type(exc).__name__}); delete the file "
                "and rerun (the same poses are made again from the seed)"
            ) from None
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
) -> dict[str, float]:
    """Paper: for each object, episodes of ``steps`` deterministic actions from the fixed starts;
    the mean confidence difference of the sequence, per object (``cdiff_<k>``) and overall
    (``mean_cdiff``). Also the C_diff of the probabilities fused over the episode after its last
    step (``fused_cdiff``, ``fused_cdiff_<k>``): what the deployable decision would be told."""
    from nbv.classifier.metrics import confidence_difference

    n = int(starts["object"].max()) + 1
    per_object: list[list[float]] = [[] for _ in range(n)]
    fused: list[list[float]] = [[] for _ in range(n)]
    for obj, pose in zip(starts["object"], starts["pose"], strict=True):
        obs, info = env.reset(options={"object": int(obj), "pose": pose})
        cdiffs = []
        for _ in range(steps):
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            cdiffs.append(info["cdiff"])
            if terminated:
                break
        per_object[int(obj)].append(float(np.mean(cdiffs)))
        fused[int(obj)].append(
            float(confidence_difference(info["fused_probabilities"], info["true_class"]))
        )
    means = [float(np.mean(v)) for v in per_object]
    fused_means = [float(np.mean(v)) for v in fused]
    return {
        "mean_cdiff": float(np.mean(means)),
        **{f"cdiff_{k}": v for k, v in enumerate(means)},
        "fused_cdiff": float(np.mean(fused_means)),
        **{f"fused_cdiff_{k}": v for k, v in enumerate(fused_means)},
    }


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
        "init_from": a.init_from or "-",
    }


def _validate_random_views(
    cfg: ExperimentConfig, run: Path, starts: dict[str, np.ndarray], files: AgentFiles
) -> None:
    """The validation of blind random views (``random_blind``, as before the IK-checked
    ``random`` existed, so agents trained before and after draw the same line; seeded from the
    config) on the agent's
    validation starts, in an env of its own so the agent's validation is untouched: the level a
    learned policy has to rise above, drawn on the validation curves."""
    from nbv.env import NextBestViewEnv
    from nbv.policies.baselines import RandomBlind

    env = NextBestViewEnv(cfg, run=run, threads=1)
    try:
        policy = RandomBlind(env, seed=derived_seed(cfg.seed, "validation_random"))
        row = run_validation(policy, env, starts, cfg.agent.val_steps)
    finally:
        env.close()
    atomic_write_json(files.validation_random, row)


def train(
    cfg: ExperimentConfig, run: Path, name: str, log: Callable[[str], Any] = print
) -> TrainingSummary:
    """Train (or resume) one agent; return the training summary."""
    import torch
    from stable_baselines3.common.callbacks import CallbackList

    from nbv.agent.backend import sbx_sac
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
    if cfg.agent.backend == "sbx":
        sbx_sac()  # installed, or a one-line error before anything is written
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
        _validate_random_views(cfg, run, starts, files)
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
            _flush(model)  # the last step's update, deferred with agent.overlap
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
                model, init, f"retrain {cfg.agent.init_from!r} or set agent.init_from=''"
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


def _finished(out: Path, cfg: ExperimentConfig) -> TrainingSummary | None:
    """The training summary of an agent that has reached ``agent.total_steps`` (else None)."""
    files = AgentFiles(out)
    if not files.training.exists() or not files.best.exists():
        return None
    summary = TrainingSummary.load(files.training)
    return summary if summary.steps >= cfg.agent.total_steps else None


def _flush(model: Any) -> None:
    """Run the gradient steps an ``agent.overlap`` model has deferred (others defer none)."""
    from nbv.agent.overlap import flush

    flush(model)


CHECKPOINT = "checkpoint.json"
_CHECKPOINT_FILES = ("model.zip", "replay_buffer.npz", "generators.json")
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def write_checkpoint(
    out: Path, model: Any, rows: list[dict[str, Any]], seconds: float, at_starts: bool
) -> None:
    """All or nothing: the files go into a new ``checkpoints/step_<N>/`` folder, then
    ``checkpoint.json`` (with their hashes) is written atomically and older folders removed."""
    import shutil

    _flush(model)  # agent.overlap: the deferred update belongs to this checkpoint
    step = int(model.num_timesteps)
    folder = AgentFiles(out).checkpoint(step)
    committed = read_checkpoint(out) if (out / CHECKPOINT).exists() else None
    if committed is not None and committed["num_timesteps"] == step:
        # the same step again (the last one, after a final validation): the model and buffer
        # are those already committed; rewriting them in place would break the commit
        hashes = committed["sha256"]
        folder = out / committed["folder"]
    else:
        save_model(model, folder / "model.zip")
        save_replay_buffer(model.replay_buffer, folder / "replay_buffer.npz")
        save_generators(model, folder / "generators.json", at_starts)
        hashes = {f: file_sha256(folder / f) for f in _CHECKPOINT_FILES}
    state = {
        "num_timesteps": step,
        "folder": folder.relative_to(out).as_posix(),
        "sha256": hashes,
        "validation": rows,
        "seconds": seconds,
    }
    atomic_write_json(out / CHECKPOINT, state)
    for old in AgentFiles(out).checkpoints.iterdir():
        if old != folder:
            shutil.rmtree(old, ignore_errors=True)


def read_checkpoint(out: Path) -> dict[str, Any] | None:
    """The last complete checkpoint's state (None: none yet), its files checked against their
    hashes; a damaged one is a one-line error that says what to delete."""
    path = out / CHECKPOINT
    if not path.exists():
        if (out / "checkpoint" / "state.json").exists():
            raise DataError(
                f"agent folder {str(out)!r} holds a checkpoint of an older nbv (checkpoint/); "
                "delete that folder to retrain this agent"
            )
        return None
    state = read_json(path, "agent checkpoint state")
    restart = f"delete {str(path)!r} to restart this agent from scratch"
    try:
        folder = out / str(state["folder"])
        int(state["num_timesteps"]), float(state["seconds"]), list(state["validation"])
        hashes = dict(state["sha256"])
    except (KeyError, TypeError, ValueError):
        raise DataError(f"agent checkpoint state {str(path)!r} is damaged; {restart}") from None
    for f in _CHECKPOINT_FILES:
        if not (folder / f).is_file() or file_sha256(folder / f) != hashes.get(f):
            raise DataError(
                f"agent checkpoint file {str(folder / f)!r} is missing or does not match "
                f"{CHECKPOINT}; {restart}"
            )
    return state


def save_generators(model: Any, path: Path, at_starts: bool) -> None:
    """Everything random a resumed ``learn()`` continues from, as JSON: numpy's and torch's global
    generators (SB3 samples minibatches and actions from them), the action space's (random
    actions before ``learning_starts``), and each env's episode start (:meth:`NextBestViewEnv.
    episode_start`); ``exact`` when every env has just started an episode (``at_starts``), so
    that resetting them from those starts puts them where they were."""
    import torch

    # SB3 draws minibatch indices from numpy's legacy global generator: its state, as it is
    _, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # noqa: NPY002
    env = model.get_env()
    state = {
        "numpy": {
            "keys": np.asarray(keys).tolist(),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "torch": torch.get_rng_state().tolist(),
        "torch_cuda": [t.tolist() for t in torch.cuda.get_rng_state_all()]
        if torch.cuda.is_available()
        else [],
        "action_space": model.action_space.np_random.bit_generator.state,
        "episode_starts": env.env_method("episode_start"),
        "exact": at_starts,
    }
    atomic_write_json(path, state)


def restore_generators(model: Any, vec: Any, path: Path) -> bool:
    """Put back :func:`save_generators`' state after ``SAC.load`` (which reseeds everything) and
    start each env's episode again from its start; True when that makes the resume exact."""
    import torch

    state = read_json(path, "agent checkpoint generators")
    try:
        vec.reset()  # uses up the seeds SAC.load gave the envs (a seeded reset restarts them)
        for i, start in enumerate(state["episode_starts"]):
            vec.env_method("replay_episode_start", start, indices=[i])
        obs = vec.reset()
        np.random.set_state(  # noqa: NPY002
            (
                "MT19937",
                np.asarray(state["numpy"]["keys"], dtype=np.uint32),
                state["numpy"]["pos"],
                state["numpy"]["has_gauss"],
                state["numpy"]["cached"],
            )
        )
        torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
        if state["torch_cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(
                [torch.tensor(t, dtype=torch.uint8) for t in state["torch_cuda"]]
            )
        model.action_space.np_random.bit_generator.state = state["action_space"]
        exact = bool(state["exact"])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise DataError(
            f"agent checkpoint file {str(path)!r} is damaged ({type(exc).__name__}); "
            f"delete {str(path.parent.parent.parent / CHECKPOINT)!r} to restart this agent"
        ) from None
    exact = exact and np.array_equal(obs, model._last_obs)
    model._last_obs = obs
    model._last_episode_starts = np.ones(vec.num_envs, dtype=bool)
    return exact


def save_replay_buffer(buffer: Any, path: Path) -> None:
    """SB3's replay buffer as plain arrays (the filled part only) in an npz: no pickle."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {
        k: getattr(buffer, k)[:n] for k in _BUFFER_ARRAYS if getattr(buffer, k, None) is not None
    }
    arrays["pos"] = np.array(buffer.pos)
    arrays["full"] = np.array(buffer.full)
    atomic_save_npz(path, arrays)


def load_replay_buffer(buffer: Any, path: Path) -> None:
    """Fill ``buffer`` from :func:`save_replay_buffer`'s file (read without pickle)."""
    data = read_npz(path, "replay buffer")
    try:
        for k in _BUFFER_ARRAYS:
            target = getattr(buffer, k, None)
            if target is None:
                continue
            src = data[k]
            if src.shape[1:] != target.shape[1:] or len(src) > len(target):
                raise ValueError(f"{k} has shape {src.shape}, the buffer {target.shape}")
            target[: len(src)] = src
        buffer.pos, buffer.full = int(data["pos"]), bool(data["full"])
    except (KeyError, ValueError) as exc:
        raise DataError(f"replay buffer {str(path)!r} does not fit this agent ({exc})") from None


def check_agent_name(name: str) -> None:
    from nbv.config import preset_names

    base = name.split("-")[0]
    if not base.startswith("agent") or base not in preset_names():
        raise ConfigError(
            f"--agent: invalid value {name!r} (allowed: agent1, agent2, agent3, agent4, agent5)"
        )
