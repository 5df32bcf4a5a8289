"""The image sets S_objects and S_robot (``images/``): stage 1 of the study."""

from __future__ import annotations

import time
from pathlib import Path

from nbv.config import ExperimentConfig
from nbv.results import (
    ImageSetManifest,
)
from nbv.stages import record_time


def generate_dataset(cfg: ExperimentConfig, run: Path) -> ImageSetManifest:
    from tqdm import tqdm

    from nbv.data.generate import generate_image_sets

    t0 = time.perf_counter()
    bar = tqdm(total=None, desc="image sets (chunks)", unit="chunk", disable=None)
    found: list[int] = []  # the chunks done when the call began (its first progress report)

    def progress(done: int, total: int) -> None:
        if not found:
            found.append(done)
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        manifest = generate_image_sets(cfg, run, progress)
    finally:
        bar.close()
    if found[0] < manifest.chunks:  # a call that found the image sets done adds nothing
        record_time(run, "dataset", time.perf_counter() - t0)
    return manifest
