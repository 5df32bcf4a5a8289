"""``--reuse``: another run's image sets and classifiers taken into a new run when they were
made with the same settings (nbv.stages.reuse)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from conftest import tiny_copy
from nbv.cli import main
from nbv.errors import ConfigError
from nbv.run import RunLayout, RunLock, open_run
from nbv.stages.classifiers import train_model
from nbv.stages.reuse import MADE_FROM, reuse_parts
from nbv.study import sweep


def _files(folder: Path) -> dict[str, str]:
    """Every file under ``folder``: its path and its bytes' hash."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_a_run_takes_the_parts_made_with_its_settings_and_nothing_else(
    tiny_run: Path, tmp_path: Path
):
    source_before = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in tiny_run.rglob("*")}
    # another env, agent and evaluation: the image sets and classifiers are the same
    sets = ["env.unreachable=closest", "agent.total_steps=77", "eval.episodes_per_object=1"]
    run, cfg = open_run(tmp_path / "new", "tiny", sets)
    assert reuse_parts(cfg, run, tiny_run) == ["images", "classifiers"]
    new, old = RunLayout(run), RunLayout(tiny_run)
    assert _files(new.images) == _files(old.images)
    assert _files(new.classifiers) == _files(old.classifiers)
    # their seconds and what made them go with them; the source folder is named
    times, before = json.loads(new.timings.read_text()), json.loads(old.timings.read_text())
    stages = [s for _, made_by in MADE_FROM.values() for s in made_by]
    assert {"dataset", "classifier_objects"} <= set(times)
    assert times == {k: before[k] for k in stages if k in before}  # not the agents' (if any)
    made, origin = json.loads(new.provenance.read_text()), json.loads(old.provenance.read_text())
    assert set(made) == set(times)
    for stage in times:
        assert made[stage] == {**origin[stage], "reused_from": str(tiny_run.resolve())}
    # the stage finds its work done: no epoch trained, no second added
    assert train_model(cfg, run, "objects").epochs_this_call == 0
    assert json.loads(new.timings.read_text()) == times
    # again (a resumed command): nothing more is taken, nothing replaced
    assert reuse_parts(cfg, run, tiny_run) == []
    assert _files(new.images) == _files(old.images)
    # the source is only read
    after = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in tiny_run.rglob("*")}
    assert after == source_before


def test_classifiers_of_another_recipe_are_not_taken(tiny_run: Path, tmp_path: Path, capsys):
    run, cfg = open_run(tmp_path / "new", "tiny", ["classifier.lr=0.002"])
    assert reuse_parts(cfg, run, tiny_run) == ["images"]
    said = capsys.readouterr().out
    assert "classifiers of" in said and "classifier.lr" in said  # said, with the key
    assert not RunLayout(run).classifiers.exists()
    # classifiers are taken only on the image sets they were trained on
    run2, cfg2 = open_run(tmp_path / "own-images", "tiny")
    RunLayout(run2).images.mkdir()
    assert reuse_parts(cfg2, run2, tiny_run) == []


def test_a_source_that_cannot_be_reused_is_a_clear_error(tiny_run: Path, tmp_path: Path, capsys):
    run, cfg = open_run(tmp_path / "new", "tiny", ["seed=5"])
    with pytest.raises(ConfigError, match=r"--reuse .*another config \(seed: run has 0, given 5\)"):
        reuse_parts(cfg, run, tiny_run)
    with pytest.raises(ConfigError, match="not an nbv run folder"):
        reuse_parts(cfg, run, tmp_path)
    with pytest.raises(ConfigError, match="this run's own folder"):
        reuse_parts(cfg, run, run)
    assert not RunLayout(run).images.exists()
    # nbv reproduce --reuse: the same check, before any work
    other = tmp_path / "r"
    args = ["reproduce", "--preset", "tiny", "--set", "seed=5", "--run", str(other)]
    assert main([*args, "--reuse", str(tiny_run)]) == 2
    assert "seed: run has 0, given 5" in capsys.readouterr().err
    assert not RunLayout(other).images.exists()


def test_sweep_checks_every_source_before_any_work(tmp_path: Path, capsys, monkeypatch):
    import nbv.study

    reuse = tmp_path / "old-sweep"
    open_run(reuse / "seed-1", "tiny", ["seed=1", "dataset.poses=17"])  # made otherwise
    runs = tmp_path / "sweep"
    with pytest.raises(ConfigError, match=r"seed-1'.*dataset.poses"):
        sweep("tiny", [], runs, [0, 1], reuse=reuse)
    assert not runs.exists()  # seed 0 (nothing to reuse for it) was not started
    code = main(["sweep", "--config", "tiny", "--seeds", "0", "--runs", str(runs), "--reuse",
                 str(tmp_path / "nothing"), "--local-sequential"])  # fmt: skip
    assert code == 2
    assert "--reuse" in capsys.readouterr().err and not runs.exists()
    # a run folder where a sweep's folder belongs, or the sweep's own folder: refused
    with pytest.raises(ConfigError, match="a run folder, not a sweep's folder"):
        sweep("tiny", [], runs, [1], reuse=reuse / "seed-1")
    with pytest.raises(ConfigError, match="this sweep's own --runs folder"):
        sweep("tiny", [], reuse, [0], reuse=reuse)
    # each seed's study is handed its own source (none where the folder has no seed-K)
    open_run(reuse / "seed-0", "tiny")
    handed = {}
    monkeypatch.setattr(
        nbv.study, "reproduce", lambda cfg, run, jobs, src: handed.update({cfg.seed: src})
    )
    monkeypatch.setattr(
        "nbv.evaluate.report.write_sweep_report", lambda runs, folders: (runs, runs)
    )
    sweep("tiny", [], runs, [0, 2], reuse=reuse)
    assert handed == {0: reuse / "seed-0", 2: None}


def test_a_copy_cut_short_leaves_no_half_part_and_the_next_call_takes_it(
    tiny_run: Path, tmp_path: Path, monkeypatch
):
    import shutil

    import nbv.stages.reuse

    real = shutil.copytree

    calls = []

    def full_disk(src, dst, *args, **kw):  # type: ignore[no-untyped-def]
        calls.append(dst)
        real(src, dst, *args, **kw)  # (shutil's own recursion comes here too)
        if dst == calls[0]:  # the part's whole tree is written, then the disk is full
            raise OSError(28, "No space left on device")

    run, cfg = open_run(tmp_path / "new", "tiny", ["env.unreachable=closest"])
    monkeypatch.setattr(nbv.stages.reuse.shutil, "copytree", full_disk)
    with pytest.raises(OSError):
        reuse_parts(cfg, run, tiny_run)
    assert not RunLayout(run).images.exists() and not list(run.glob(".reuse-*"))
    monkeypatch.setattr(nbv.stages.reuse.shutil, "copytree", real)
    assert reuse_parts(cfg, run, tiny_run) == ["images", "classifiers"]
    times = json.loads(RunLayout(tiny_run).timings.read_text())
    assert json.loads(RunLayout(run).timings.read_text())["dataset"] == times["dataset"]
    # every part here: the same call needs no source any more (it may have been deleted)
    assert reuse_parts(cfg, run, tmp_path / "gone") == []


def test_a_source_in_use_by_another_nbv_process_is_refused(tiny_run: Path, tmp_path: Path):
    source, _ = tiny_copy(tiny_run, tmp_path / "source")
    run, cfg = open_run(tmp_path / "new", "tiny", ["env.unreachable=closest"])
    lock = RunLock(source)
    try:
        with pytest.raises(ConfigError, match="in use by another nbv process"):
            reuse_parts(cfg, run, source)
    finally:
        lock.release()
    assert reuse_parts(cfg, run, source) == ["images", "classifiers"]


def test_the_results_document_names_where_a_reused_part_was_made(tiny_run: Path, tmp_path: Path):
    run, cfg = open_run(tmp_path / "new", "tiny", ["env.unreachable=closest"])
    reuse_parts(cfg, run, tiny_run)
    out = tmp_path / "RESULTS.md"
    assert main(["results", "--runs", str(run), "--out", str(out)]) == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| 0 | `"))
    assert f"(reused from `{tiny_run.parent.name}/{tiny_run.name}`)" in row


@pytest.mark.slow
def test_a_study_that_reuses_is_the_study_made_without(tiny_run: Path, tmp_path: Path):
    import shutil

    from test_pipeline import _study_results

    made = shutil.copytree(tiny_run, tmp_path / "made")  # image sets, M(S_objects)
    assert main(["reproduce", "--run", str(made), "--jobs", "2"]) == 0
    taken = tmp_path / "taken"
    args = ["reproduce", "--preset", "tiny", "--run", str(taken), "--jobs", "2"]
    assert main([*args, "--reuse", str(made)]) == 0
    one, two = _study_results(made), _study_results(taken)
    assert len(one) > 6 and one.keys() == two.keys()
    for key in one:
        assert one[key] == two[key], key
    record = json.loads(RunLayout(taken).provenance.read_text())
    assert record["classifier_robot_pre"]["reused_from"] == str(made.resolve())
    assert "reused_from" not in record["agent_agent4"]  # trained here
