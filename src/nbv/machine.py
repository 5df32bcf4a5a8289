"""What a number was measured on: one description of the machine for the report, the benchmark
and the development tools."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def processor_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(libraries: bool = True) -> dict[str, Any]:
    """The machine and the versions of what nbv builds on (``libraries=False``: without the
    simulator, Gymnasium and SB3, which the report does not need to import)."""
    import numpy as np
    import torch

    from nbv import __version__

    info: dict[str, Any] = {
        "nbv": __version__,
        "platform": platform.platform(),
        "processor": processor_name(),
        "cpu_cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads_default": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "numpy": np.__version__,
    }
    if libraries:
        import gymnasium
        import pybullet
        import stable_baselines3

        info["pybullet_api"] = pybullet.getAPIVersion()
        info["gymnasium"] = gymnasium.__version__
        info["stable_baselines3"] = stable_baselines3.__version__
        from importlib import metadata

        for dist in ("sbx-rl", "jax"):  # agent.backend=sbx, where installed
            try:
                info[dist.replace("-", "_")] = metadata.version(dist)
            except metadata.PackageNotFoundError:
                info[dist.replace("-", "_")] = None
    return info


def source_commit() -> tuple[str | None, bool | None]:
    """The git commit of the nbv source that runs, and whether tracked files differ from it
    (None, None: not a git checkout, e.g. an installed wheel, or no git)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None, None
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit or None, bool(dirty)


def provenance() -> dict[str, Any]:
    """What a stage's results were made by: nbv's version and source commit, the machine (CPU,
    cores, GPU) and the date (UTC), as ``provenance.json`` keeps it per stage."""
    import datetime

    commit, dirty = source_commit()
    info = machine_info(libraries=False)
    return {
        "nbv": info["nbv"],
        "commit": commit,
        "dirty": dirty,
        "processor": info["processor"],
        "cpu_cores": info["cpu_cores"],
        "cuda": info["cuda"],
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }
