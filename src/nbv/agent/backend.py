"""Which SAC implementation trains an agent (``agent.backend``), and its model files.

- ``sb3``: stable-baselines3's SAC (PyTorch), the default. Its zip is SB3's, read without
  running code from it (:mod:`nbv.agent.safe_zip`).
- ``sbx``: SBX's SAC (JAX; the same algorithm and hyper-parameters behind SB3's API, the whole
  update one compiled XLA call; ``pip install -e ".[sbx]"``). SBX's own ``save`` cloudpickles
  the policy, so nbv saves its state as plain arrays instead: the actor's, critics' (with their
  targets) and entropy coefficient's parameters and Adam states, the JAX random keys and the
  step counters, in an ``.npz`` (a zip of ``.npy`` files) under the agent's usual file names
  (``model.zip``, ``best_model.zip``); loading builds the model from the run's config and reads
  the arrays with ``allow_pickle=False``, so no code from the file runs.

A file's format is read from the file, not from the config: an evaluation loads either.
docs/PERFORMANCE.md has the speed of each.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from nbv.errors import ConfigError, DataError

#: the format tag of an sbx model file (a key of its npz)
SBX_FORMAT = "nbv_sbx_sac_1"


def configure_jax() -> None:
    """XLA on one thread, as torch everywhere in nbv (docs/PERFORMANCE.md, "threads"); set before
    JAX starts (an XLA_FLAGS of the user's is kept)."""
    os.environ.setdefault(
        "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )


def sbx_sac() -> type:
    """SBX's SAC class; a clear error when SBX is not installed."""
    configure_jax()
    try:
        from sbx import SAC
    except ImportError:
        raise ConfigError(
            "agent.backend: invalid value 'sbx' (SBX is not installed: pip install -e \".[sbx]\"; "
            "allowed without it: sb3)"
        ) from None
    return SAC  # type: ignore[no-any-return]


def algo_class(backend: str, overlap: bool) -> type:
    """The SAC class of ``backend``, with its updates deferred under ``agent.overlap``."""
    from nbv.agent.overlap import overlapped

    if backend == "sbx":
        sac = sbx_sac()
    else:
        from stable_baselines3 import SAC as sac
    return overlapped(sac) if overlap else sac


def is_sbx(model: Any) -> bool:
    """Whether ``model`` is SBX's (its class or one it derives from, e.g. the overlapped one)."""
    return any(c.__module__.startswith("sbx") for c in type(model).__mro__)


def file_backend(path: Path) -> str:
    """``sbx`` for an npz written by :func:`save_model` for an SBX model, else ``sb3``."""
    try:
        with zipfile.ZipFile(path) as z:
            return "sbx" if f"{SBX_FORMAT}.npy" in z.namelist() else "sb3"
    except (OSError, zipfile.BadZipFile):
        return "sb3"  # SB3's reader gives the one-line error


def save_model(model: Any, path: Path | str) -> None:
    """An agent's model file, atomically (SB3: its zip, reproducible; SBX: plain arrays)."""
    if not is_sbx(model):
        from nbv.agent.safe_zip import save_model_zip

        save_model_zip(model, path)
        return
    from nbv.io import atomic_save_npz

    atomic_save_npz(path, _sbx_arrays(model))


def _flat(prefix: str, tree: Any) -> dict[str, np.ndarray]:
    from flax import serialization, traverse_util

    state = serialization.to_state_dict(tree)
    flat = traverse_util.flatten_dict(state, sep="/") if isinstance(state, dict) else {"": state}
    return {f"{prefix}/{k}": np.asarray(v) for k, v in flat.items()}


def _sbx_states(model: Any) -> dict[str, Any]:
    return {
        "actor": model.policy.actor_state,
        "qf": model.policy.qf_state,
        "ent_coef": model.ent_coef_state,
    }


def _sbx_arrays(model: Any) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {SBX_FORMAT: np.array(1)}
    for name, state in _sbx_states(model).items():
        out.update(_flat(name, state))
    out["key/model"] = np.asarray(model.key)
    out["key/policy"] = np.asarray(model.policy.key)
    out["key/noise"] = np.asarray(model.policy.noise_key)
    for n in ("num_timesteps", "_n_updates", "_episode_num"):
        out[f"count/{n}"] = np.array(int(getattr(model, n)))
    return out


def _read_npz(path: Path, advice: str) -> dict[str, np.ndarray]:
    from nbv.io import read_npz

    data = read_npz(path, "agent checkpoint", advice)
    if SBX_FORMAT not in data:
        raise DataError(f"agent checkpoint {str(path)!r} is not an sbx agent's; {advice}")
    return data


def _restore(model: Any, data: dict[str, np.ndarray], path: Path, advice: str, full: bool) -> None:
    """Put ``data``'s train states into ``model`` (and with ``full`` its keys and counters)."""
    import jax.numpy as jnp
    from flax import serialization, traverse_util

    try:
        for name, target in _sbx_states(model).items():
            flat = {
                k[len(name) + 1 :]: jnp.asarray(v)
                for k, v in data.items()
                if k.startswith(f"{name}/")
            }
            template = traverse_util.flatten_dict(
                serialization.to_state_dict(target), keep_empty_nodes=True, sep="/"
            )
            empty = {k: v for k, v in template.items() if v is traverse_util.empty_node}
            if flat.keys() != template.keys() - empty.keys() or any(
                flat[k].shape != np.shape(template[k]) for k in flat
            ):
                raise ValueError(f"{name} does not fit this agent's networks")
            flat.update(empty)  # empty containers (optax's), which the file cannot hold
            state = serialization.from_state_dict(
                target, traverse_util.unflatten_dict(flat, sep="/")
            )
            if name == "ent_coef":
                model.ent_coef_state = state
            else:
                setattr(model.policy, f"{name}_state", state)
        if full:
            model.key = jnp.asarray(data["key/model"])
            model.policy.key = jnp.asarray(data["key/policy"])
            model.policy.noise_key = jnp.asarray(data["key/noise"])
            for n in ("num_timesteps", "_n_updates", "_episode_num"):
                setattr(model, n, int(data[f"count/{n}"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(
            f"agent checkpoint {str(path)!r} does not fit this agent ({exc}); {advice}"
        ) from None
    model.actor = model.policy.actor
    model.qf = model.policy.qf


def make_model(cfg: Any, env: Any, kwargs: dict[str, Any]) -> Any:
    """A new SAC of ``cfg.agent.backend`` on ``env`` with SB3-style ``kwargs``
    (:func:`nbv.agent.sac.sac_kwargs`)."""
    a = cfg.agent
    algo = algo_class(a.backend, a.overlap)
    if a.backend == "sbx":
        kwargs = dict(kwargs)
        kwargs.pop("target_update_interval", None)  # always 1 (config.validate)
        policy = dict(kwargs.get("policy_kwargs") or {})
        policy.pop("activation_fn", None)  # SBX's default is ReLU, as the paper's
        kwargs["policy_kwargs"] = policy
    return algo("MlpPolicy", env, **kwargs)


def load_for_training(cfg: Any, path: Path, env: Any, kwargs: dict[str, Any], advice: str) -> Any:
    """The model of a checkpoint, to continue training it on ``env``."""
    written_by = file_backend(path)
    if written_by != cfg.agent.backend:
        raise DataError(
            f"agent checkpoint {str(path)!r} was trained with agent.backend={written_by}, not "
            f"{cfg.agent.backend}; {advice}"
        )
    if cfg.agent.backend == "sbx":
        data = _read_npz(path, advice)
        model = make_model(cfg, env, kwargs)
        _restore(model, data, path, advice, full=True)
        return model
    return _load_sb3(
        algo_class("sb3", cfg.agent.overlap),
        path,
        advice,
        env=env,
        device=cfg.agent.device,
        tensorboard_log=kwargs.get("tensorboard_log"),
        force_reset=False,  # keep the saved observation: the restored envs must match it
    )


def _load_sb3(algo: Any, path: Path, advice: str, **kwargs: Any) -> Any:
    """``algo.load(path, **kwargs)`` of an SB3 zip, no code from the file run
    (:func:`~nbv.agent.safe_zip.safe_custom_objects`); a failure is one line ending in
    ``advice``."""
    from nbv.agent.safe_zip import safe_custom_objects

    custom = safe_custom_objects(path, advice)
    try:
        return algo.load(path, custom_objects=custom, **kwargs)
    except Exception as exc:
        raise DataError(
            f"agent checkpoint {str(path)!r} cannot be loaded ({type(exc).__name__}); {advice}"
        ) from None


def initialise_from(model: Any, path: Path, advice: str) -> None:
    """``agent.init_from``: the weights and optimiser states of another agent's best model (its
    step counters and random state are not taken)."""
    backend, written_by = "sbx" if is_sbx(model) else "sb3", file_backend(path)
    if written_by != backend:
        raise DataError(
            f"agent {str(path)!r} was trained with agent.backend={written_by}, not "
            f"{backend}: an agent starts only from one of its own backend; {advice}"
        )
    if backend == "sbx":
        _restore(model, _read_npz(path, advice), path, advice, full=False)
    else:
        model.set_parameters(str(path), exact_match=True, device=model.device)


def load_policy(path: Path, cfg: Any, env: Any, advice: str) -> Any:
    """An agent's model to act with (``predict``), of whichever backend wrote ``path``."""
    if file_backend(path) == "sbx":
        import dataclasses

        data = _read_npz(path, advice)
        agent = dataclasses.replace(cfg.agent, backend="sbx", overlap=False)
        small = dataclasses.replace(cfg, agent=agent)
        model = make_model(
            small,
            env,
            {
                "buffer_size": 1,  # acts only
                "policy_kwargs": {"net_arch": list(cfg.agent.net_arch)},
                "learning_starts": 0,
                "seed": cfg.seed,
                "verbose": 0,
            },
        )
        _restore(model, data, path, advice, full=True)
        return model
    from stable_baselines3 import SAC

    return _load_sb3(SAC, path, advice, device=cfg.agent.device)
