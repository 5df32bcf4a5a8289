"""docs/RESULTS.md is generated from run folders (``nbv results``): studies grouped by config,
each with what made it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from conftest import fake_evaluation, tiny_copy


def test_each_stage_records_what_made_it(tmp_path: Path):
    from nbv.run import RunLayout
    from nbv.stages import record_time

    record_time(tmp_path, "dataset", 1.5)
    made = json.loads(RunLayout(tmp_path).provenance.read_text())
    assert set(made) == {"dataset"}
    assert set(made["dataset"]) == {
        "nbv", "commit", "dirty", "processor", "cpu_cores", "cuda", "date"
    }  # fmt: skip
    assert made["dataset"]["cpu_cores"] >= 1
    # a damaged provenance.json does not stop the next stage: it is started again
    RunLayout(tmp_path).provenance.write_bytes(b"\x00garbage")
    record_time(tmp_path, "classifier_objects", 2.0)
    assert set(json.loads(RunLayout(tmp_path).provenance.read_text())) == {"classifier_objects"}


def test_results_document_groups_runs_into_studies_and_says_what_made_them(
    tiny_run: Path, tmp_path: Path
):
    from nbv.cli import main
    from nbv.stages import record_time

    a, _ = tiny_copy(tiny_run, tmp_path / "a", parts=("images",))
    b, _ = tiny_copy(tiny_run, tmp_path / "b", ["seed=1"], parts=("images",))
    c, _ = tiny_copy(tiny_run, tmp_path / "c", ["eval.steps=2"], parts=("images",))
    record_time(a, "dataset", 60.0)
    out = tmp_path / "RESULTS.md"
    assert main(["results", "--runs", str(a), str(b), str(c), "--out", str(out)]) == 0
    text = out.read_text()
    assert f"`nbv results --runs {a} {b} {c} --out {out}`" in text  # the command that made it
    sections = text.split("\n## ")[1:]
    assert [s.splitlines()[0] for s in sections] == [
        "The tiny preset, seeds 0, 1",
        "The tiny preset as it was (eval.steps: run has 2, the preset now 3), seed 0",
    ]
    rows = {line.split(" | ")[1]: line for line in text.splitlines() if line.startswith("| 0 | `")}
    assert "| yes |" in rows[f"`{a}`"]  # the preset as it is now
    assert "| no (eval.steps: run has 2, the preset now 3) |" in rows[f"`{c}`"]
    assert "not recorded" not in rows[f"`{a}`"] and "cores" in rows[f"`{a}`"]
    assert "not recorded (made before provenance.json)" in rows[f"`{c}`"]
    assert "| 0 | 1.0 | - |" in text  # a's stages summed: 60 s


def test_each_study_with_evaluations_gets_a_figure_of_its_curves_over_the_seeds(
    tiny_run: Path, tmp_path: Path
):
    from nbv.cli import main
    from nbv.evaluate.report import seed_curves

    runs = []
    for seed, rand in enumerate(([0.5, 0.6, 0.7], [0.5, 0.7, 0.7])):
        run, _ = tiny_copy(tiny_run, tmp_path / f"s{seed}", [f"seed={seed}"], parts=("images",))
        curves = {"agent": [0.5, 0.8, 0.9], "random": rand, "oracle": [0.5, 1.0, 1.0]}
        fake_evaluation(run, curves, {p: {"deployable": p != "oracle"} for p in curves})
        runs.append(run)
    # the agent first, then its label-free baselines; not the oracle (it uses the label)
    curves = seed_curves(runs)
    assert list(curves) == ["a5"] and list(curves["a5"]) == ["agent", "random"]
    mean, lo, hi, n = curves["a5"]["random"]
    assert n == 2
    assert np.allclose(mean, [0.5, 0.65, 0.7]) and lo is not None and hi is not None
    assert lo[1] < 0.65 < hi[1] and np.isclose(lo[2], 0.7) and np.isclose(hi[2], 0.7)  # no spread
    assert seed_curves(runs[:1])["a5"]["agent"] == ([0.5, 0.8, 0.9], None, None, 1)

    docs = tmp_path / "docs"
    (docs / "results").mkdir(parents=True)
    (docs / "results" / "RESULTS-study-9-old.png").write_bytes(b"a study no longer in it")
    (docs / "results" / "keep.png").write_bytes(b"not one of the document's figures")
    other = docs / "OTHER.md"  # another document beside it keeps its own figures
    assert main(["results", "--runs", str(runs[0]), "--out", str(other)]) == 0
    out = docs / "RESULTS.md"
    assert main(["results", "--runs", *map(str, runs), "--out", str(out)]) == 0
    figure = docs / "results" / "RESULTS-study-1-tiny.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "](results/RESULTS-study-1-tiny.png)" in out.read_text()
    assert not (docs / "results" / "RESULTS-study-9-old.png").exists()
    assert (docs / "results" / "keep.png").exists()
    assert (docs / "results" / "OTHER-study-1-tiny.png").exists()
    assert "](results/OTHER-study-1-tiny.png)" in other.read_text()


def test_a_run_folders_digest_makes_the_same_document_where_the_folder_is_gone(
    tiny_run: Path, tmp_path: Path, capsys
):
    import re
    import shutil

    from nbv.cli import main
    from nbv.evaluate.results_doc import digest_name
    from nbv.results import ClassifierAccuracy
    from nbv.run import RunLayout, read_times
    from nbv.stages import record_time

    runs = []
    for seed, rand in enumerate(([0.5, 0.6, 0.7], [0.5, 0.7, 0.7])):
        run, _ = tiny_copy(tiny_run, tmp_path / f"s{seed}", [f"seed={seed}"], parts=("images",))
        # not in name order, and two baselines tied after all actions (the first in the
        # evaluation's order is the strongest): a digest keeps the order
        curves = {
            "agent": [0.5, 0.8, 0.9],
            "random": rand,
            "sweep": [0.5, 0.55, 0.6],
            "fixed_tour": [0.5, 0.65, 0.7],
            "oracle": [0.5, 1.0, 1.0],
        }
        extra = {
            p: {
                "deployable": p != "oracle",
                "refused_actions": 0.1 * seed,
                "new_views_per_episode": 2.0,
            }
            for p in curves
        }
        fake_evaluation(run, curves, extra)
        record_time(run, "dataset", 60.0 + seed)
        for jobs, seconds in ((16, 120.0), (4, 60.0)):
            record_time(run, f"reproduce_jobs{jobs}", seconds, RunLayout(run).wall_time)
        assert list(read_times(RunLayout(run).wall_time)) == ["reproduce_jobs16", "reproduce_jobs4"]
        accuracy = {"accuracy": 70.0 + seed / 3, "per_class": [], "n_test": 9, "paper": 68.39}
        ClassifierAccuracy(
            preset="tiny", image_size_px=32, width=0.5, models={"objects": {"objects": accuracy}}
        ).to_json(RunLayout(run).accuracy_json)
        runs.append(run)
    other, _ = tiny_copy(tiny_run, tmp_path / "other", ["eval.steps=2"], parts=())
    runs.append(other)  # a second study, without provenance, times or evaluations

    out = tmp_path / "docs" / "RESULTS.md"
    assert main(["results", "--runs", *map(str, runs), "--out", str(out)]) == 0
    from_folders = out.read_text()
    figure = out.parent / "results" / "RESULTS-study-1-tiny.png"
    drawn = figure.read_bytes()
    digests = sorted((out.parent / "results" / "digests").glob("*.json"))
    assert len(digests) == 3 and all(len(d.read_bytes()) < 50_000 for d in digests)

    for run in runs:  # the folders are gone: their digests make the same document
        shutil.rmtree(run)
    named = [out.parent / "results" / "digests" / digest_name(str(r)) for r in runs]
    assert set(named) == set(digests)
    figure.unlink()
    assert main(["results", "--runs", *map(str, named), "--out", str(out)]) == 0
    text = out.read_text()
    note = text.split("\n\n")[2]
    assert note.startswith("Runs given as digests (`.json`) were read from them")
    assert text.replace(note + "\n\n", "").split("\n", 3)[3] == from_folders.split("\n", 3)[3]
    assert "| 1 | 1.0 | 2.0 min with --jobs 16, 1.0 min with --jobs 4 |" in text  # seed 1's times
    assert "70.3" in text  # and its classifier
    assert "a5 does not beat random, the strongest label-free" in text  # the first of the tie
    assert "Refused actions (% of the actions)" in text
    assert figure.read_bytes() == drawn

    damaged = tmp_path / "damaged.json"
    damaged.write_text(named[0].read_text().replace('"digest": 1', '"digest": 99'))
    before = out.read_bytes()
    assert main(["results", "--runs", str(damaged), "--out", str(out)]) == 2
    assert re.search(r"run digest .*damaged.json.* is damaged", capsys.readouterr().err)
    damaged.write_text(named[0].read_text().replace('"steps": 3', '"steps": -3'))
    assert main(["results", "--runs", str(damaged), "--out", str(out)]) == 2
    assert re.search(
        r"run digest .*damaged.json.*: its config is not valid", capsys.readouterr().err
    )
    assert main(["results", "--runs", str(tmp_path), "--out", str(out)]) == 2
    assert "neither an nbv run folder" in capsys.readouterr().err
    damaged.write_text(named[0].read_text().replace('"seed": 0,', ""))
    assert main(["results", "--runs", str(damaged), "--out", str(out)]) == 2
    assert "its config: damaged or incomplete (no 'seed'" in capsys.readouterr().err
    assert main(["results", "--runs", str(named[0]), str(named[0]), "--out", str(out)]) == 2
    assert "the same study with the same seed (0" in capsys.readouterr().err  # not counted twice
    stale = named[1].read_text().replace(f'"run": "{runs[1]}"', '"run": "elsewhere/seed-1"')
    named[1].write_text(stale)  # a digest file of another run where this run's would go
    again, _ = tiny_copy(tiny_run, runs[1], ["seed=1"], parts=())
    assert main(["results", "--runs", str(again), "--out", str(out)]) == 2
    assert "holds run 'elsewhere/seed-1'" in capsys.readouterr().err
    assert out.read_bytes() == before  # nothing written on bad input


def test_the_results_document_in_docs_is_the_commands_output():
    text = (Path(__file__).resolve().parents[1] / "docs" / "RESULTS.md").read_text()
    first = text.split("\n## ", 1)[0]
    assert "by `nbv results --runs " in first and "do not edit it by hand" in first
    assert "\n## The quick preset, seeds " in text  # the README's main job is in it
