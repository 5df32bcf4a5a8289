"""An agent's checkpoint format: ``checkpoints/step_<N>/`` with ``model.zip`` (its backend's
format), ``replay_buffer.npz`` (plain arrays: loading it cannot run code) and
``generators.json`` (every random state a resumed ``learn()`` continues from), committed by
``checkpoint.json`` (step, folder, the files' SHA-256, validation rows, wall time), written
last, so a crash between files leaves the previous complete checkpoint in charge."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nbv.agent.backend import save_model
from nbv.errors import DataError
from nbv.io import (
    atomic_save_npz,
    atomic_write_json,
    file_sha256,
    read_json,
    read_npz,
)
from nbv.run import AgentFiles


def flush(model: Any) -> None:
    """Run the gradient steps an ``agent.overlap`` model has deferred (others defer none)."""
    from nbv.agent.overlap import flush as run_deferred

    run_deferred(model)


CHECKPOINT = "checkpoint.json"
_CHECKPOINT_FILES = ("model.zip", "replay_buffer.npz", "generators.json")
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def write_checkpoint(
    out: Path, model: Any, rows: list[dict[str, Any]], seconds: float, at_starts: bool
) -> None:
    """All or nothing: the files go into a new ``checkpoints/step_<N>/`` folder, then
    ``checkpoint.json`` (with their hashes) is written atomically and older folders removed."""
    import shutil

    flush(model)  # agent.overlap: the deferred update belongs to this checkpoint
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
