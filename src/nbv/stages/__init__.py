"""The study's stages, one module each, every one a function of (config, run folder) that
resumes where it stopped: ``images`` (the image sets), ``classifiers`` (train and evaluate
the three models), ``agents`` (an agent preset on the run, its training) and ``evaluation``
(an agent and every registered baseline on the same start poses). :mod:`nbv.study` orders
them; the CLI calls one per command. What every stage shares is here: its log line and its
wall time (:class:`StageClock`).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

from nbv.io import atomic_write_json, exclusive
from nbv.machine import provenance
from nbv.run import RunLayout, pending_times, read_times


def log(msg: str) -> None:
    print(msg, flush=True)


def record_time(run: Path, stage: str, seconds: float, path: Path | None = None) -> None:
    """Add this call's wall time to ``timings.json`` (or ``path``), summed over resumed calls;
    a stage calls it only when it did work (a call that finds it done adds nothing).
    Stages that run at once (``nbv reproduce --jobs``) update it under a lock."""
    layout = RunLayout(run)
    path = path or layout.timings
    with _exclusive(run):
        _add_time(path, stage, seconds)
        if path == layout.timings:  # what made this stage's results (the last call's)
            atomic_write_json(layout.provenance, {**_provenance(layout), stage: provenance()})


class StageClock:
    """One call's wall time for one stage, kept while it runs, so that a killed call's seconds
    are not lost: every ``every`` seconds, and when the call ends however it ends, its seconds
    so far are written to :func:`pending_times` under this call's id. When the call ends
    normally, its seconds are added to ``timings.json`` (or ``path``) if it did work (the
    stage says so with :meth:`worked`; a call that finds the stage done adds nothing), and so
    are those of the stage's earlier calls that were cut short (kill -9, a lost machine): they
    did the stage's work too. A stage runs in one process at a time (a run folder takes one nbv
    process), so every other call id of the stage is such an earlier call. A kill -9 loses at
    most ``every`` seconds, and so does a call that raises (an error, Ctrl-C, SIGTERM) before
    its first beat: a command refused before any work leaves no file behind.

        with StageClock(run, "classifier_objects") as clock:
            result = train(...)
            if result.epochs_this_call:
                clock.worked()
    """

    def __init__(self, run: Path, stage: str, path: Path | None = None, every: float = 30.0):
        self.run, self.stage, self.every = run, stage, every
        self.path = path or RunLayout(run).timings
        self.call = f"{os.getpid()}-{time.time_ns()}"
        self._worked = self._beats = False
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)

    def worked(self) -> None:
        """This call did some of the stage's work: its seconds count."""
        self._worked = True

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self._t0

    def __enter__(self) -> StageClock:
        self._t0 = time.perf_counter()
        self._beat.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._beat.join()
        if kind is not None:  # cut short: its seconds stay pending for the call that resumes
            if self._beats:  # (one cut short before its first beat is lost, as with kill -9)
                self._write_pending(self.seconds)
            return
        seconds = self.seconds
        with _exclusive(self.run):
            pending = _read_pending(pending_times(self.path))
            earlier = pending.pop(self.stage, {})
            earlier.pop(self.call, None)
            cut_short = sum(float(v) for v in earlier.values())
            _write_or_remove(pending_times(self.path), pending)
        if self._worked:
            record_time(self.run, self.stage, seconds + cut_short, self.path)
        elif cut_short:  # the killed call did the work; this one found it done
            with _exclusive(self.run):
                _add_time(self.path, self.stage, cut_short)

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.every):
            # bookkeeping never stops a stage (a full disk stops it where it writes)
            with contextlib.suppress(Exception):
                self._write_pending(self.seconds)
                self._beats = True

    def _write_pending(self, seconds: float) -> None:
        with _exclusive(self.run):
            pending = _read_pending(pending_times(self.path))
            pending.setdefault(self.stage, {})[self.call] = round(seconds, 2)
            atomic_write_json(pending_times(self.path), pending)


def _read_pending(path: Path) -> dict[str, dict[str, float]]:
    """:func:`pending_times`' file; a damaged one (only seconds of cut-short calls) is started
    again rather than stopping a stage."""
    from nbv.errors import DataError

    try:
        data = read_times(path, "pending stage timings")
    except DataError:
        return {}
    ok = isinstance(data, dict) and all(
        isinstance(calls, dict)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in calls.values())
        for calls in data.values()
    )
    return data if ok else {}


def _exclusive(run: Path) -> contextlib.AbstractContextManager[None]:
    """The run's timings lock, held while ``timings.json``, ``wall_time.json`` or their
    pending files are read and written."""
    return exclusive(RunLayout(run).timings_lock)


def _add_time(path: Path, stage: str, seconds: float) -> None:
    """Add ``seconds`` to ``stage`` in ``path``; the caller holds the timings lock."""
    data = read_times(path)
    data[stage] = round(float(data.get(stage, 0.0)) + seconds, 2)
    atomic_write_json(path, data)


def _write_or_remove(path: Path, data: dict[str, Any]) -> None:
    if data:
        atomic_write_json(path, data)
    else:
        path.unlink(missing_ok=True)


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
