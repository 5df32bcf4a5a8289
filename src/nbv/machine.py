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
