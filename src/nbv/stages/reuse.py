"""Another run folder's image sets and classifiers taken into a new run (``nbv reproduce
--reuse``, ``nbv sweep --reuse``), so that a study that changes only what comes after them
(the env, the agents, the evaluation) does not make them again.

What each part depends on is its config's sections (:data:`MADE_FROM`): the image sets on the
seed, the scene and the dataset settings, the classifiers on those and the classifier recipe
(execution settings such as ``dataset.workers`` and ``classifier.threads`` included: nothing
shows that they cannot change a result). A part is taken only when the source's stored config
agrees on all of them, so it is what this run would make itself with the same code on the same
kind of machine (the stages are deterministic: ``tests/test_resume.py``,
``tests/test_pipeline.py``; ``provenance.json`` says which commit and machine made the part,
and the log says when that commit is not this one). A part the source had not finished is
taken as it is and resumed here, as after a crash (a stage resumed here is then recorded as
made here). A part this run has already is never replaced, so calling again (after a crash,
or on a finished run) changes nothing, and needs no source once every part is here. The
source is only read, and is refused while another nbv process holds it.

Each taken part keeps what its source recorded: its seconds in ``timings.json`` (so that a
study's sum of stages is still what making it cost) and its ``provenance.json`` entries (the
commit, machine and date that made it) with ``reused_from`` added, the source folder.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from nbv.config import ExperimentConfig, to_dict
from nbv.errors import ConfigError
from nbv.io import atomic_write_json
from nbv.run import LOCK_FILE, RunLayout, first_difference, read_times
from nbv.stages import _exclusive, _provenance, log

#: each part of a run folder that can be taken: the config sections it is made from, and the
#: stages whose seconds and provenance go with it
MADE_FROM: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "images": (("seed", "scene", "dataset"), ("dataset",)),
    "classifiers": (
        ("seed", "scene", "dataset", "classifier"),
        (
            "classifier_objects",
            "classifier_robot",
            "classifier_robot_pre",
            "classifier_evaluate",
        ),
    ),
}


def check_reusable(cfg: ExperimentConfig, source: Path) -> ExperimentConfig:
    """The stored config of ``source``, checked: a :class:`ConfigError` when it is not a run
    folder or made its image sets with other settings than ``cfg`` (then nothing of it can be
    taken), naming the first differing key."""
    from nbv.run import open_run

    source = Path(source)
    if not RunLayout(source).config.exists():
        raise ConfigError(f"--reuse {str(source)!r}: not an nbv run folder (no config.yaml)")
    _, made = open_run(source)  # its stored config; the source is only read
    diff = _difference(to_dict(cfg), to_dict(made), MADE_FROM["images"][0])
    if diff:
        raise ConfigError(
            f"--reuse {str(source)!r}: its image sets were made with another config ({diff}); "
            "nothing of it can be reused (a source must agree on seed, scene and dataset)"
        )
    return made


def has_every_part(run: Path) -> bool:
    """Whether ``run`` has every part that ``--reuse`` takes (then it needs no source)."""
    layout = RunLayout(run)
    return all(getattr(layout, part).exists() for part in MADE_FROM)


def reuse_parts(cfg: ExperimentConfig, run: Path, source: Path) -> list[str]:
    """Take into ``run`` (whose config is ``cfg``) the parts of ``source`` made with the same
    settings that ``run`` lacks; returns the parts taken. Raises :class:`ConfigError` as
    :func:`check_reusable` does, when the source is ``run`` itself, or when another nbv
    process holds the source."""
    dst = RunLayout(run)
    if has_every_part(run):
        return []  # nothing left to take: the source is not needed (it may be gone)
    source = Path(source)
    if source.resolve() == Path(run).resolve():
        raise ConfigError(f"--reuse {str(source)!r}: is this run's own folder")
    made = check_reusable(cfg, source)
    _check_not_in_use(source)
    ours, theirs = to_dict(cfg), to_dict(made)
    src = RunLayout(source)
    taken = []
    for part, (sections, _) in MADE_FROM.items():
        have = getattr(src, part)
        if getattr(dst, part).exists() or not have.exists():
            continue
        if part != "images" and not _images_from(dst, source):
            continue  # classifiers only on the source's own image sets
        diff = _difference(ours, theirs, sections)
        if diff:
            log(f"[reuse] {part} of {source} not taken: made with another config ({diff})")
            continue
        _carry_records(source, run, part)  # first: a crash before the copy ends leaves them
        _copy_tree(have, getattr(dst, part))
        taken.append(part)
        log(f"[reuse] {part} taken from {source}{_other_commit(source, part)}")
    return taken


def _check_not_in_use(source: Path) -> None:
    """Refuse a source that an nbv process is writing (its ``RunLock`` held), without writing
    to it: a copy taken then could mix files of two epochs."""
    import fcntl

    lock = source / LOCK_FILE
    if not lock.exists():
        return
    with lock.open("r") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = fh.read().strip() or "unknown"
            raise ConfigError(
                f"--reuse {str(source)!r}: in use by another nbv process ({holder}); wait for "
                "it to finish"
            ) from None
        fcntl.flock(fh, fcntl.LOCK_UN)


def _other_commit(source: Path, part: str) -> str:
    """' (made at commit X; this is Y)' when the source's part was made by another commit."""
    from nbv.machine import provenance

    made = {
        str(m.get("commit"))
        for s, m in _provenance(RunLayout(source)).items()
        if s in MADE_FROM[part][1] and isinstance(m, dict) and m.get("commit")
    }
    now = str(provenance().get("commit"))
    others = sorted(c[:10] for c in made if c != now)
    return f" (made at commit {', '.join(others)}; this is {now[:10]})" if others else ""


def _difference(ours: dict[str, Any], theirs: dict[str, Any], sections: tuple[str, ...]) -> str:
    """The first key of ``sections`` where the two configs differ ('' if none)."""
    return (
        first_difference({k: theirs.get(k) for k in sections}, {k: ours.get(k) for k in sections})
        or ""
    )


def _images_from(layout: RunLayout, source: Path) -> bool:
    """Whether the run's image sets were taken from ``source``."""
    made = _provenance(layout).get("dataset") or {}
    return made.get("reused_from") == str(Path(source).resolve())


def _copy_tree(src: Path, dst: Path) -> None:
    """``src`` copied to ``dst`` all or nothing: into a temporary folder beside it, then
    renamed; a failed copy (a full disk) removes what it wrote, and a crash leaves only a
    ``.reuse-*`` folder that the next call with ``--reuse`` replaces."""
    tmp = dst.with_name(f".reuse-{dst.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        shutil.copytree(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _carry_records(source: Path, run: Path, part: str) -> None:
    """The source's seconds and provenance of ``part``'s stages, into ``run``'s files."""
    stages = MADE_FROM[part][1]
    src, dst = RunLayout(source), RunLayout(run)
    times = read_times(src.timings) if src.timings.exists() else {}
    made = _provenance(src)
    origin = str(Path(source).resolve())
    with _exclusive(run):
        ours = read_times(dst.timings)
        ours.update({s: times[s] for s in stages if s in times and s not in ours})
        atomic_write_json(dst.timings, ours)
        record = _provenance(dst)
        for s in stages:
            if s in made and s not in record:
                record[s] = {**made[s], "reused_from": origin}
        if part == "images" and "dataset" not in record:  # made before provenance.json
            record["dataset"] = {"reused_from": origin}
        atomic_write_json(dst.provenance, record)
