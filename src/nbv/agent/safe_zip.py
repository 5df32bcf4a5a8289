"""Agent zips (stable-baselines3's format): loaded without running code from them, saved so
that identical runs give identical files.

stable-baselines3 saves a model as a zip whose ``data`` entry is JSON, with some values
cloudpickled (the policy class, the spaces, the learning-rate schedule, the last observation,
...), and its ``load`` unpickles those: a crafted ``model.zip`` or ``best_model.zip`` in a run
folder would run its code (a SHA-256 beside it does not help, it lives in the same folder). The
weights (``policy.pth`` and the optimisers) are read by SB3 with ``torch.load(weights_only=True)``.

:func:`safe_custom_objects` unpickles each of those values itself with an unpickler that finds
only the classes and functions that nbv's own agents hold (the "restricting globals" recipe
of Python's pickle documentation) and gives the results to SB3 as ``custom_objects``, which SB3
then uses instead of unpickling anything. A value that needs anything else is refused with a
one-line :class:`~nbv.errors.DataError` before SB3 reads the file.
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import re
import zipfile
from collections import deque
from pathlib import Path
from typing import Any

from nbv.errors import DataError

#: (module, name) of everything a pickled value of nbv's agents may refer to: classes that are
#: rebuilt from their state (no code of the file runs) and numpy's own rebuilders
ALLOWED = frozenset(
    {
        ("collections", "deque"),
        ("gymnasium.spaces.box", "Box"),
        ("numpy", "dtype"),
        ("numpy", "ndarray"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),  # TQC's target entropy is a numpy float32
        ("numpy.core.multiarray", "scalar"),
        ("numpy.random._pcg64", "PCG64"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._pickle", "__generator_ctor"),
        ("numpy.random.bit_generator", "SeedSequence"),
        ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
        ("stable_baselines3.common.buffers", "ReplayBuffer"),
        ("stable_baselines3.common.type_aliases", "TrainFreq"),
        ("stable_baselines3.common.type_aliases", "TrainFrequencyUnit"),
        ("stable_baselines3.common.utils", "ConstantSchedule"),
        ("stable_baselines3.common.utils", "FloatSchedule"),
        ("stable_baselines3.sac.policies", "SACPolicy"),
        ("sb3_contrib.tqc.policies", "TQCPolicy"),  # agent.algorithm: tqc, crossq
        ("sb3_contrib.crossq.policies", "CrossQPolicy"),
        ("torch.nn.modules.activation", "ReLU"),
    }
)


#: the entries of an SB3 SAC / TQC / CrossQ zip, and the top-level keys of its ``data`` (what
#: ``save`` writes for nbv's agents): anything else is refused, since SB3's ``load`` puts every
#: key of ``data`` on the model (an ``env`` key would be built with ``gym.make``, which imports the
#: module an id names) and follows every name of ``pytorch_variables.pth`` as an attribute path
ENTRIES = frozenset(
    {
        "data",
        "policy.pth",
        "actor.optimizer.pth",
        "critic.optimizer.pth",
        "ent_coef_optimizer.pth",
        "pytorch_variables.pth",
        "_stable_baselines3_version",
        "system_info.txt",
    }
)
PICKLED_KEYS = frozenset(
    {
        "policy_class",
        "policy_kwargs",
        "_last_obs",
        "_last_episode_starts",
        "_last_original_obs",
        "ep_info_buffer",
        "ep_success_buffer",
        "observation_space",
        "action_space",
        "replay_buffer_class",
        "train_freq",
        "lr_schedule",
        "target_entropy",  # a float (SAC, CrossQ) or a pickled numpy float32 (TQC)
    }
)
PLAIN_KEYS = frozenset(
    {
        "verbose",
        "num_timesteps",
        "_total_timesteps",
        "_num_timesteps_at_start",
        "seed",
        "action_noise",
        "start_time",
        "learning_rate",
        "tensorboard_log",
        "_episode_num",
        "use_sde",
        "sde_sample_freq",
        "_current_progress_remaining",
        "_stats_window_size",
        "_n_updates",
        "n_envs",
        "buffer_size",
        "batch_size",
        "learning_starts",
        "tau",
        "gamma",
        "gradient_steps",
        "optimize_memory_usage",
        "replay_buffer_kwargs",
        "n_steps",
        "use_sde_at_warmup",
        "ent_coef",
        "target_update_interval",
        "top_quantiles_to_drop_per_net",  # TQC
        "policy_delay",  # CrossQ
        "batch_norm_stats",
        "batch_norm_stats_target",
    }
)
#: what pytorch_variables.pth may hold (SAC's entropy coefficient, learned or fixed)
VARIABLES = frozenset({"log_ent_coef", "ent_coef_tensor"})


def _plain(value: Any) -> bool:
    """JSON scalars, and lists / mappings of them (no object SB3 would build)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return ":serialized:" not in value and all(_plain(v) for v in value.values())
    return False


class _Refused(Exception):
    pass


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in ALLOWED:
            raise _Refused(f"{module}.{name}")
        return super().find_class(module, name)


def safe_custom_objects(path: Path | str, advice: str = "delete it and rerun") -> dict[str, Any]:
    """Every pickled value of the zip's ``data``, unpickled with :data:`ALLOWED` only, to pass
    to ``SAC.load(..., custom_objects=...)`` (then SB3 unpickles nothing). Anything else, or a
    file that is not such a zip, is a one-line :class:`DataError` naming the file (and the
    value), ending in ``advice`` (what to delete and rerun)."""
    import torch

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            data = json.loads(archive.read("data"))
            variables = (
                torch.load(
                    io.BytesIO(archive.read("pytorch_variables.pth")),
                    map_location="cpu",
                    weights_only=True,
                )
                if "pytorch_variables.pth" in names
                else {}
            )
        if not isinstance(data, dict) or not isinstance(variables, dict):
            raise ValueError("data is not a mapping")
    except (OSError, KeyError, ValueError, RuntimeError, zipfile.BadZipFile) as exc:
        raise DataError(
            f"agent checkpoint {str(path)!r} cannot be loaded ({type(exc).__name__}); {advice}"
        ) from None

    def refuse(what: str) -> DataError:
        return DataError(
            f"agent checkpoint {str(path)!r}: {what}, which nbv never saves in an agent (it "
            f"could run code or change the agent), so it was not loaded; {advice}"
        )

    for name in names:
        if name not in ENTRIES:
            raise refuse(f"it holds the entry {name!r}")
    for name in variables:
        if name not in VARIABLES:
            raise refuse(f"its pytorch_variables.pth names {name!r}")
    for key, value in data.items():
        if key in PLAIN_KEYS and not _plain(value):
            raise refuse(f"its value {key!r} is not plain data")
        if key not in PLAIN_KEYS | PICKLED_KEYS:
            raise refuse(f"it holds the key {key!r}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key not in PICKLED_KEYS or not (isinstance(value, dict) and ":serialized:" in value):
            continue
        try:
            raw = base64.b64decode(value[":serialized:"])
            out[key] = _RestrictedUnpickler(io.BytesIO(raw)).load()
        except _Refused as exc:
            raise refuse(f"its value {key!r} needs {exc}") from None
        except Exception as exc:
            raise DataError(
                f"agent checkpoint {str(path)!r} cannot be loaded (its value {key!r} is "
                f"damaged: {type(exc).__name__}); {advice}"
            ) from None
    return out


#: a memory address in the readable part of SB3's ``data`` ("<function f at 0x7f5a...>")
_ADDRESS = re.compile(r" at 0x[0-9a-f]+")


def save_model_zip(model: Any, path: Path | str) -> None:
    """``model.save`` atomically, then made reproducible: SB3 writes the readable copies of its
    pickled values with memory addresses in them, the wall-clock start of ``learn()``, each
    episode's elapsed time, the step its ``learn()`` call began at (a resumed run's differs;
    used for the fps log only), and stamps some entries with the time, so two identical runs made
    different files (and ``agent_sha256`` in metrics.json differed). The addresses are dropped
    (SB3 reads only the pickled part of those values), the times and that step saved as 0, every entry
    dated 1980-01-01, as SB3 already dates the weights. (The run folder's path, in
    ``tensorboard_log``, stays: the same run in another folder is another file.)"""
    from nbv.io import atomic_save_with

    def write(tmp: Path) -> None:
        # the wall clock: when learn() started (reset by every learn()) and each episode's
        # elapsed time in the Monitor's records (logged nowhere); saved as 0
        # (where this learn() began: a resumed run's N)
        names = ("start_time", "_num_timesteps_at_start", "ep_info_buffer")
        kept = {n: getattr(model, n) for n in names if hasattr(model, n)}
        try:
            for n in ("start_time", "_num_timesteps_at_start"):
                if n in kept:
                    setattr(model, n, 0)
            episodes = kept.get("ep_info_buffer")
            if episodes is not None:
                model.ep_info_buffer = deque(
                    ({**e, "t": 0.0} if "t" in e else e for e in episodes), maxlen=episodes.maxlen
                )
            model.save(tmp)
        finally:
            for n, value in kept.items():
                setattr(model, n, value)
        if not zipfile.is_zipfile(tmp):  # a stand-in model of the tests writes its own format
            return
        with zipfile.ZipFile(tmp) as z:
            entries = [(info, z.read(info.filename)) for info in z.infolist()]
        with zipfile.ZipFile(tmp, "w") as z:
            for info, raw in entries:
                if info.filename == "data":
                    raw = _ADDRESS.sub("", raw.decode()).encode()
                fixed = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
                fixed.compress_type = info.compress_type
                fixed.external_attr = info.external_attr
                z.writestr(fixed, raw)

    atomic_save_with(path, write)
