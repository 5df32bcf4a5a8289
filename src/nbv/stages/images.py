"""The image sets S_objects and S_robot (``images/``): stage 1 of the study."""

from __future__ import annotations

from pathlib import Path

from nbv.config import ExperimentConfig
from nbv.results import (
    ImageSetManifest,
)
from nbv.stages import StageClock


def generate_dataset(cfg: ExperimentConfig, run: Path) -> ImageSetManifest:
    from tqdm import tqdm

    from nbv.data.generate import generate_image_sets

    bar = tqdm(total=None, desc="image sets (chunks)", unit="chunk", disable=None)
    found: list[int] = []  # the chunks done when the call began (its first progress report)

    def progress(done: int, total: int) -> None:
        if not found:
            found.append(done)
        bar.total = total
        bar.n = done
        bar.refresh()

    with StageClock(run, "dataset") as clock:
        try:
            manifest = generate_image_sets(cfg, run, progress)
        finally:
            bar.close()
        if found[0] < manifest.chunks:  # a call that found the image sets done adds nothing
            clock.worked()
    return manifest
