"""The study's stages, one module each, every one a function of (config, run folder) that
resumes where it stopped: ``images`` (the image sets), ``classifiers`` (train and evaluate
the three models), ``agents`` (an agent preset on the run, its training) and ``evaluation``
(an agent and every registered baseline on the same start poses). :mod:`nbv.study` orders
them; the CLI calls one per command. What every stage shares is here: its log line and its
wall time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nbv.io import atomic_write_json
from nbv.machine import provenance
from nbv.run import RunLayout, read_times


def log(msg: str) -> None:
    print(msg, flush=True)


def record_time(run: Path, stage: str, seconds: float, path: Path | None = None) -> None:
    """Add this call's wall time to ``timings.json`` (or ``path``), summed over resumed calls;
    a stage calls it only when it did work (a call that finds it done adds nothing).
    Stages that run at once (``nbv reproduce --jobs``) update it under a lock."""
    from nbv.io import exclusive

    layout = RunLayout(run)
    path = path or layout.timings
    with exclusive(layout.timings_lock):
        data = read_times(path)
        data[stage] = round(float(data.get(stage, 0.0)) + seconds, 2)
        atomic_write_json(path, data)
        if path == layout.timings:  # what made this stage's results (the last call's)
            atomic_write_json(layout.provenance, {**_provenance(layout), stage: provenance()})


def _provenance(layout: RunLayout) -> dict[str, Any]:
    """``provenance.json`` as it is; a damaged one (it says nothing a stage needs) is started
    again rather than stopping the stage that has just done its work."""
    from nbv.errors import DataError
    from nbv.io import read_json

    if not layout.provenance.exists():
        return {}
    try:
        made = read_json(layout.provenance, "provenance")
    except DataError:
        return {}
    return made if isinstance(made, dict) else {}
