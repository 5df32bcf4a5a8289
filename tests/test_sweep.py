"""``nbv sweep``: one run folder per seed, each the same as ``nbv reproduce`` with that seed alone,
and the across-seed report (without Ray: ``--local-sequential``)."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from nbv.cli import main


def _numbers(run: Path) -> dict[str, object]:
    out: dict[str, object] = {
        "accuracy": json.loads((run / "classifiers" / "accuracy.json").read_text())
    }
    for f in sorted((run / "eval").glob("*/summary.json")):
        out[str(f.relative_to(run))] = json.loads(f.read_text())
    return out


@pytest.mark.slow  # three tiny studies: about two minutes on an idle 2-core machine
def test_a_local_sweep_is_reproduce_per_seed_and_reports_across_seeds(tmp_path: Path, capsys):
    runs = tmp_path / "sweep"
    sets = ["--set", "reproduce.agents=[agent4-deployable]"]  # one agent: the test stays short
    sweep = ["sweep", "--config", "tiny", *sets, "--seeds", "0", "1", "--runs", str(runs)]
    assert main([*sweep, "--local-sequential", "--jobs", "1"]) == 0
    for seed in (0, 1):
        assert (runs / f"seed-{seed}" / "report.md").exists()
    alone = tmp_path / "alone"
    assert (
        main(
            [
                "reproduce",
                "--config",
                "tiny",
                *sets,
                "--set",
                "seed=1",
                "--run",
                str(alone),
                "--jobs",
                "1",
            ]
        )
        == 0
    )
    assert _numbers(runs / "seed-1") == _numbers(alone)
    assert _numbers(runs / "seed-0") != _numbers(alone)
    md = (runs / "report.md").read_text()
    assert "over 2 runs (seeds)" in md and "| agent4-deployable | agent | 2 |" in md
    assert (runs / "report.html").exists()
    # a second call resumes: nothing is redone, the same numbers
    before = _numbers(runs / "seed-0")
    assert main([*sweep, "--local-sequential"]) == 0
    assert _numbers(runs / "seed-0") == before
    capsys.readouterr()
    # another study in the same folder is refused, naming the difference
    assert (
        main(
            ["sweep", "--config", "tiny", "--seeds", "0", "--runs", str(runs), "--local-sequential"]
        )
        == 2
    )
    assert "reproduce.agents" in capsys.readouterr().err
    if importlib.util.find_spec("ray") is None:
        assert main(["sweep", "--config", "tiny", "--seeds", "0", "--runs", str(runs)]) == 2
        assert "--local-sequential" in capsys.readouterr().err
    shutil.rmtree(alone)


def test_sweep_arguments_are_checked_before_any_work(tmp_path: Path, capsys):
    runs = tmp_path / "sweep"
    base = ["sweep", "--config", "tiny", "--runs", str(runs)]
    assert main([*base, "--seeds", "0", "0", "--local-sequential"]) == 2
    assert "different seeds" in capsys.readouterr().err
    assert main([*base, "--seeds", "0", "--set", "seed=x", "--local-sequential"]) == 2
    assert "seed" in capsys.readouterr().err
    if importlib.util.find_spec("ray") is None:
        assert main([*base, "--seeds", "0"]) == 2
        err = capsys.readouterr().err
        assert "Ray is not installed" in err and "--local-sequential" in err
    assert not runs.exists()
