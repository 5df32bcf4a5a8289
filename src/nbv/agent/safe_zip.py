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
        ("torch.nn.modules.activation", "ReLU"),
    }
)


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
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
        if not isinstance(data, dict):
            raise ValueError("data is not a mapping")
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise DataError(
            f"agent checkpoint {str(path)!r} cannot be loaded ({type(exc).__name__}); {advice}"
        ) from None
    out: dict[str, Any] = {}
    for key, value in data.items():
        if not (isinstance(value, dict) and ":serialized:" in value):
            continue
        try:
            raw = base64.b64decode(value[":serialized:"])
            out[key] = _RestrictedUnpickler(io.BytesIO(raw)).load()
        except _Refused as exc:
            raise DataError(
                f"agent checkpoint {str(path)!r}: its value {key!r} needs {exc}, which nbv "
                f"never saves in an agent (it could run code), so it was not loaded; {advice}"
            ) from None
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
    episode's elapsed time, and stamps some entries with the time, so two identical runs made
    different files (and ``agent_sha256`` in metrics.json differed). The addresses are dropped
    (SB3 reads only the pickled part of those values), the times saved as 0 and every entry is
    dated 1980-01-01, as SB3 already dates the weights. (The run folder's path, in
    ``tensorboard_log``, stays: the same run in another folder is another file.)"""
    from nbv.io import atomic_save_with

    def write(tmp: Path) -> None:
        # the wall clock: when learn() started (reset by every learn()) and each episode's
        # elapsed time in the Monitor's records (logged nowhere); saved as 0
        started, episodes = model.start_time, model.ep_info_buffer
        model.start_time = 0
        if episodes is not None:
            model.ep_info_buffer = deque(
                ({**e, "t": 0.0} if "t" in e else e for e in episodes), maxlen=episodes.maxlen
            )
        try:
            model.save(tmp)
        finally:
            model.start_time, model.ep_info_buffer = started, episodes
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
