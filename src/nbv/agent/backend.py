"""Which implementation trains an agent (``agent.backend``) with which algorithm
(``agent.algorithm``), and its model files.

- ``sb3``: stable-baselines3's SAC (PyTorch), the default; TQC and CrossQ from sb3-contrib
  (the same API; ``pip install -e ".[contrib]"``). Its zip is SB3's, read without running code
  from it (:mod:`nbv.agent.safe_zip`).
- ``sbx``: SBX's SAC, TQC or CrossQ (JAX; the same algorithms and hyper-parameters behind SB3's
  API, the whole update one compiled XLA call; ``pip install -e ".[sbx]"``). SBX's own ``save``
  cloudpickles the policy, so nbv saves its state as plain arrays instead: the actor's,
  critics' (with their targets and batch statistics) and entropy coefficient's parameters and
  Adam states, the JAX random keys, the step counters and the algorithm's name, in an ``.npz``
  (a zip of ``.npy`` files) under the agent's usual file names (``model.zip``,
  ``best_model.zip``); loading builds the model from the run's config and reads the arrays
  with ``allow_pickle=False``, so no code from the file runs.

A file's format and algorithm are read from the file, not from the config: an evaluation loads
either. docs/PERFORMANCE.md has the speed of each.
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


#: ``agent.algorithm`` -> its class's name in stable-baselines3 / sb3-contrib and in SBX
ALGORITHMS = {"sac": "SAC", "tqc": "TQC", "crossq": "CrossQ"}


def sbx_class(algorithm: str = "sac") -> type:
    """SBX's class of ``algorithm``; a clear error when SBX is not installed."""
    configure_jax()
    try:
        import sbx
    except ImportError:
        raise ConfigError(
            "agent.backend: invalid value 'sbx' (SBX is not installed: pip install -e \".[sbx]\"; "
            "allowed without it: sb3)"
        ) from None
    return getattr(sbx, ALGORITHMS[algorithm])  # type: ignore[no-any-return]


def sb3_class(algorithm: str = "sac") -> type:
    """stable-baselines3's SAC, or sb3-contrib's TQC / CrossQ; a clear error without it."""
    if algorithm == "sac":
        from stable_baselines3 import SAC

        return SAC
    try:
        import sb3_contrib
    except ImportError:
        raise ConfigError(
            f"agent.algorithm: invalid value {algorithm!r} with agent.backend=sb3 (sb3-contrib "
            'is not installed: pip install -e ".[contrib]"; allowed without it: sac)'
        ) from None
    return getattr(sb3_contrib, ALGORITHMS[algorithm])  # type: ignore[no-any-return]


def algo_class(backend: str, overlap: bool, algorithm: str = "sac") -> type:
    """The class of ``algorithm`` in ``backend``, with its updates deferred under
    ``agent.overlap``."""
    from nbv.agent.overlap import overlapped

    algo = sbx_class(algorithm) if backend == "sbx" else sb3_class(algorithm)
    return overlapped(algo) if overlap else algo


def model_algorithm(model: Any) -> str:
    """``sac``, ``tqc`` or ``crossq``: the algorithm of ``model`` (of either backend)."""
    names = {c.__name__ for c in type(model).__mro__}
    return next((a for a, n in ALGORITHMS.items() if n in names and a != "sac"), "sac")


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


#: the train states of an SBX policy (TQC has two critics' states, SAC and CrossQ one)
_POLICY_STATES = ("actor", "qf", "qf1", "qf2")


def _sbx_states(model: Any) -> dict[str, Any]:
    states = {
        name: getattr(model.policy, f"{name}_state")
        for name in _POLICY_STATES
        if hasattr(model.policy, f"{name}_state")
    }
    return {**states, "ent_coef": model.ent_coef_state}


def _sbx_arrays(model: Any) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {SBX_FORMAT: np.array(1)}
    out["algorithm"] = np.array(model_algorithm(model))  # a unicode array, no pickle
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


def _restore(
    model: Any,
    data: dict[str, np.ndarray],
    path: Path,
    advice: str,
    full: bool,
    keep_ent_coef: bool = False,
) -> None:
    """Put ``data``'s train states into ``model`` (and with ``full`` its keys and counters;
    without it, the entropy coefficient's value only with ``keep_ent_coef``)."""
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
                if not (full or keep_ent_coef):  # as SB3's set_parameters: not its value
                    state = state.replace(params=target.params)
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
    if hasattr(model.policy, "qf"):  # SBX's TQC keeps its critics apart
        model.qf = model.policy.qf


def make_model(cfg: Any, env: Any, kwargs: dict[str, Any]) -> Any:
    """A new model of ``cfg.agent.algorithm`` in ``cfg.agent.backend`` on ``env`` with
    SB3-style ``kwargs`` (:func:`nbv.agent.sac.sac_kwargs`)."""
    a = cfg.agent
    algo = algo_class(a.backend, a.overlap, a.algorithm)
    kwargs = dict(kwargs)
    if a.backend == "sbx" or a.algorithm == "crossq":
        # SBX updates the targets every gradient step; CrossQ has none (config.validate)
        kwargs.pop("target_update_interval", None)
    if a.algorithm == "crossq":
        kwargs.pop("tau", None)
    if a.backend == "sbx":
        policy = dict(kwargs.get("policy_kwargs") or {})
        policy.pop("activation_fn", None)  # SBX's default is ReLU, as the paper's
        kwargs["policy_kwargs"] = policy
    return algo("MlpPolicy", env, **kwargs)


def file_algorithm(path: Path, advice: str) -> str:
    """``sac``, ``tqc`` or ``crossq``: the algorithm that wrote the model file ``path``, read
    from the file (an SBX file from its ``algorithm`` array, absent before TQC and CrossQ; an SB3
    zip from its policy class, unpickled by the restricted unpickler)."""
    if file_backend(path) == "sbx":
        return _npz_algorithm(_read_npz(path, advice))
    from nbv.agent.safe_zip import safe_custom_objects

    return _policy_algorithm(safe_custom_objects(path, advice).get("policy_class"))


def _npz_algorithm(data: dict[str, np.ndarray]) -> str:
    return str(data["algorithm"]) if "algorithm" in data else "sac"


def _policy_algorithm(policy_class: Any) -> str:
    # stable_baselines3.sac.policies.SACPolicy, sb3_contrib.tqc.policies.TQCPolicy, ...
    parts = getattr(policy_class, "__module__", "").split(".")
    return parts[-2] if len(parts) >= 2 and parts[-2] in ALGORITHMS else "sac"


def _check_algorithm(path: Path, written_by: str, wanted: str, advice: str) -> None:
    if written_by != wanted:
        raise DataError(
            f"agent {str(path)!r} was trained with agent.algorithm={written_by}, not {wanted}: "
            f"an agent continues or starts only from one of its own algorithm; {advice}"
        )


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
        _check_algorithm(path, _npz_algorithm(data), cfg.agent.algorithm, advice)
        model = make_model(cfg, env, kwargs)
        _restore(model, data, path, advice, full=True)
        return model
    return _load_sb3(
        path,
        advice,
        cfg.agent.algorithm,
        cfg.agent.overlap,
        env=env,
        device=cfg.agent.device,
        tensorboard_log=kwargs.get("tensorboard_log"),
        force_reset=False,  # keep the saved observation: the restored envs must match it
    )


def _load_sb3(
    path: Path, advice: str, algorithm: str | None, overlap: bool = False, **kwargs: Any
) -> Any:
    """``load(path, **kwargs)`` of an SB3 zip by the class of the algorithm that wrote it (which
    must be ``algorithm`` unless None), no code from the file run
    (:func:`~nbv.agent.safe_zip.safe_custom_objects`); a failure is one line ending in
    ``advice``."""
    from nbv.agent.safe_zip import safe_custom_objects

    custom = safe_custom_objects(path, advice)
    written_by = _policy_algorithm(custom.get("policy_class"))
    if algorithm is not None:
        _check_algorithm(path, written_by, algorithm, advice)
    algo: Any = algo_class("sb3", overlap, written_by)
    try:
        return algo.load(path, custom_objects=custom, **kwargs)
    except Exception as exc:
        raise DataError(
            f"agent checkpoint {str(path)!r} cannot be loaded ({type(exc).__name__}); {advice}"
        ) from None


def initialise_from(model: Any, path: Path, advice: str, keep_ent_coef: bool = False) -> None:
    """``agent.init_from``: the weights and optimiser states of another agent's best model (its
    step counters and random state are not taken). The entropy coefficient starts again at its
    initial value (its optimiser's state is taken), with either backend: SB3's
    ``set_parameters`` does not carry ``log_ent_coef``, and SBX's agents, which until
    2026-12-21 kept the coefficient agent4 had learnt, now start as SB3's do; with
    ``keep_ent_coef`` (``agent.init_ent_coef: keep``) it is the starting agent's."""
    backend, written_by = "sbx" if is_sbx(model) else "sb3", file_backend(path)
    if written_by != backend:
        raise DataError(
            f"agent {str(path)!r} was trained with agent.backend={written_by}, not "
            f"{backend}: an agent starts only from one of its own backend; {advice}"
        )
    if backend == "sbx":
        data = _read_npz(path, advice)
        _check_algorithm(path, _npz_algorithm(data), model_algorithm(model), advice)
        _restore(model, data, path, advice, full=False, keep_ent_coef=keep_ent_coef)
    else:
        _check_algorithm(path, file_algorithm(path, advice), model_algorithm(model), advice)
        model.set_parameters(str(path), exact_match=True, device=model.device)
        if keep_ent_coef:
            _keep_sb3_ent_coef(model, path, advice)


def _keep_sb3_ent_coef(model: Any, path: Path, advice: str) -> None:
    """The learnt entropy coefficient of the SB3 agent at ``path`` into ``model`` (which
    ``set_parameters`` leaves at its initial value)."""
    import torch
    from stable_baselines3.common.save_util import load_from_zip_file

    if getattr(model, "log_ent_coef", None) is None:
        raise DataError(
            f"agent.init_ent_coef=keep: {str(path)!r} has no learnt entropy coefficient "
            "(agent.ent_coef is a number); set agent.init_ent_coef=reset"
        )
    try:
        _, _, variables = load_from_zip_file(str(path), device=model.device, load_data=False)
        value = (variables or {})["log_ent_coef"]
    except Exception as exc:
        raise DataError(
            f"agent {str(path)!r}: its entropy coefficient cannot be read ({type(exc).__name__}); "
            f"{advice}"
        ) from None
    with torch.no_grad():
        model.log_ent_coef.copy_(value)


def load_policy(path: Path, cfg: Any, env: Any, advice: str) -> Any:
    """An agent's model to act with (``predict``), of whichever backend and algorithm wrote
    ``path``."""
    if file_backend(path) == "sbx":
        import dataclasses

        data = _read_npz(path, advice)
        algorithm = _npz_algorithm(data)
        agent = dataclasses.replace(cfg.agent, backend="sbx", overlap=False, algorithm=algorithm)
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
    return _load_sb3(path, advice, None, device=cfg.agent.device)
