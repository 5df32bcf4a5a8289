"""The study end to end on the tiny preset, through the CLI, plus determinism of its artefacts."""

from __future__ import annotations

import contextlib
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from nbv.cli import main


def test_image_sets_are_deterministic_and_shared(tiny_run: Path, tmp_path: Path):
    from nbv.config import load_config
    from nbv.data.generate import load_image_set
    from nbv.run import open_run
    from nbv.stages.images import generate_dataset

    cfg = load_config("tiny")
    objects = load_image_set(tiny_run, "objects", cfg)
    robot = load_image_set(tiny_run, "robot", cfg)
    # the same poses and the same split for every class and both sets
    assert np.array_equal(objects.meta["pose_id"], robot.meta["pose_id"])
    assert np.array_equal(objects.split, robot.split)
    for k in range(3):
        assert set(objects.meta["pose_id"][objects.labels == k]) == set(range(cfg.dataset.poses))
    assert np.all(objects.meta["position_error_m"] < cfg.scene.arm.position_tolerance_m)
    vf = robot.meta["visible_fraction"]
    assert np.all((vf >= 0) & (vf <= 1))
    counts = [len(objects.indices(s)) for s in ("train", "val", "test")]
    assert counts == [3 * 32, 3 * 4, 3 * 4]
    # same seed -> byte-identical chunks; another seed -> other poses
    run2, cfg2 = open_run(tmp_path / "again", "tiny")
    generate_dataset(cfg2, run2)
    for sub in ("objects", "robot"):
        for a in sorted((tiny_run / "images" / sub).glob("*.npy")):
            assert a.read_bytes() == (run2 / "images" / sub / a.name).read_bytes()
    run3, cfg3 = open_run(tmp_path / "seed1", "tiny", ["seed=1", "dataset.sets=[objects]"])
    generate_dataset(cfg3, run3)
    other = load_image_set(run3, "objects", cfg3)
    assert not np.array_equal(other.meta["commanded"], objects.meta["commanded"])


def test_export_png_tree(tiny_run: Path, tmp_path: Path, capsys):
    assert (
        main(
            [
                "dataset",
                "export-png",
                "--run",
                str(tiny_run),
                "--out",
                str(tmp_path / "png"),
                "--sets",
                "robot",
            ]
        )
        == 0
    )
    files = sorted((tmp_path / "png" / "robot").glob("*/*/*.png"))
    assert len(files) == 120
    assert {f.parent.parent.name for f in files} == {"train", "val", "test"}
    assert {f.parent.name for f in files} == {"Object_01", "Object_02", "Object_03"}


def test_agent_evaluation_and_report(tiny_run: Path, capsys):
    run = str(tiny_run)
    assert main(["agent", "train", "--agent", "agent4", "--run", run]) == 0
    training = json.loads((tiny_run / "agents" / "agent4" / "training.json").read_text())
    assert training["steps"] == 60
    with (tiny_run / "agents" / "agent4" / "validation.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [30, 60]
    ckpt = tiny_run / "agents" / "agent4" / "checkpoints" / "step_000000060"
    assert (ckpt / "replay_buffer.npz").exists() and (ckpt / "model.zip").exists()
    assert not (tiny_run / "agents" / "validation.png").exists()  # the report draws it
    # validation starts: one list per scene mode, shared by every agent of that mode
    assert (tiny_run / "agents" / "val_starts_objects.npz").exists()
    assert not list((tiny_run / "agents" / "agent4").glob("*starts*"))
    # random views on the same validation starts: the curve's reference line
    random_level = json.loads(
        (tiny_run / "agents" / "agent4" / "validation_random.json").read_text()
    )
    for column in ("mean_cdiff", "fused_cdiff"):  # as validation.csv: per view, and fused
        prefix = "cdiff" if column == "mean_cdiff" else column
        per_object = [random_level[f"{prefix}_{k}"] for k in range(3)]
        assert random_level[column] == pytest.approx(np.mean(per_object))
        assert -1.0 <= random_level[column] <= 1.0

    assert main(["evaluate", "--agent", "agent4", "--run", run]) == 0
    out = capsys.readouterr().out
    for policy in ("agent", "start_only", "random", "sweep", "greedy", "oracle"):
        assert policy in out
        steps = tiny_run / "eval" / "agent4" / policy / "steps.csv"
        with steps.open() as fh:
            table = list(csv.DictReader(fh))
        assert len(table) == 3 * 2 * (3 + 1)  # classes x episodes x (start + actions)
        for col in (
            "policy",
            "object",
            "episode",
            "step",
            "true_class",
            "predicted_class",
            "conf_true",
            "cdiff",
            "max_prob",
            "x",
            "qw",
            "p0",
            "new_view",
            "renders",
            "classifier_calls",
        ):
            assert col in table[0]
        assert all(r["new_view"] == "True" for r in table if r["step"] == "0")
        metrics = json.loads((steps.parent / "metrics.json").read_text())
        assert len(metrics["accuracy_vs_actions"]["fused"]) == 4
        assert metrics["inputs"]["classifier_sha256"]
        assert set(metrics["knows"]) == {
            "label_in_observation",
            "label_in_choice",
            "simulator_look_ahead",
        }
    # every policy saw the same start poses
    starts = {}
    for policy in ("agent", "random", "oracle"):
        with (tiny_run / "eval" / "agent4" / policy / "steps.csv").open() as fh:
            starts[policy] = [
                (r["object"], r["x"], r["qw"]) for r in csv.DictReader(fh) if r["step"] == "0"
            ]
    assert starts["agent"] == starts["random"] == starts["oracle"]
    first = (tiny_run / "eval" / "agent4" / "summary.json").read_text()
    # resuming skips finished policies; deleting one recomputes it identically
    (tiny_run / "eval" / "agent4" / "random" / "metrics.json").unlink()
    assert main(["evaluate", "--agent", "agent4", "--run", run]) == 0
    assert (tiny_run / "eval" / "agent4" / "summary.json").read_text() == first
    # an agent retrained since its evaluation is evaluated again; the baselines are reused
    _retrain_in_place(tiny_run / "agents" / "agent4" / "best_model.zip")
    random_metrics = (tiny_run / "eval" / "agent4" / "random" / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["evaluate", "--agent", "agent4", "--run", run]) == 0
    assert "evaluating again" in capsys.readouterr().out
    from nbv.io import file_sha256

    agent_metrics = json.loads(
        (tiny_run / "eval" / "agent4" / "agent" / "metrics.json").read_text()
    )
    assert agent_metrics["inputs"]["agent_sha256"] == file_sha256(
        tiny_run / "agents" / "agent4" / "best_model.zip"
    )
    assert (
        tiny_run / "eval" / "agent4" / "random" / "metrics.json"
    ).stat().st_mtime_ns == random_metrics

    # the label-free variant: the same validation and evaluation starts as agent4
    assert (
        main(["agent", "train", "--agent", "agent4", "--observation", "deployable", "--run", run])
        == 0
    )
    assert main(["evaluate", "--agent", "agent4-deployable", "--run", run]) == 0
    assert sorted(p.name for p in (tiny_run / "agents").glob("*starts*")) == [
        "val_starts_objects.npz"
    ]
    with (tiny_run / "eval" / "agent4-deployable" / "agent" / "steps.csv").open() as fh:
        deployable_starts = [
            (r["object"], r["x"], r["qw"]) for r in csv.DictReader(fh) if r["step"] == "0"
        ]
    assert deployable_starts == starts["agent"]
    summary = json.loads((tiny_run / "eval" / "agent4-deployable" / "summary.json").read_text())
    # every policy's metrics recomputed here from its steps.csv, by another implementation:
    # per episode the product of the new views' probabilities after k actions, the most
    # confident new view, the new views and the refused actions
    for policy in summary["policies"]:
        folder = tiny_run / "eval" / "agent4-deployable" / policy
        with (folder / "steps.csv").open() as fh:
            table = list(csv.DictReader(fh))
        metrics = json.loads((folder / "metrics.json").read_text())
        episodes: dict[tuple[str, str], list[dict[str, str]]] = {}
        for r in table:
            episodes.setdefault((r["object"], r["episode"]), []).append(r)
        fused_ok = [0] * 4
        confident_ok = [0] * 4
        new_views = refused = actions = 0
        for rows in episodes.values():
            rows.sort(key=lambda r: int(r["step"]))
            log_p = np.zeros(3)
            best = (-1.0, -1)
            for r in rows:
                k = int(r["step"])
                probs = np.array([float(r[f"p{c}"]) for c in range(3)])
                if r["new_view"] == "True":
                    new_views += 1
                    log_p += np.log(np.clip(probs, 1e-12, 1.0))
                    if probs.max() > best[0]:
                        best = (probs.max(), int(np.argmax(probs)))
                if k > 0:
                    actions += 1
                    refused += r["reachable"] == "False"
                fused_ok[k] += int(np.argmax(log_p)) == int(r["true_class"])
                confident_ok[k] += best[1] == int(r["true_class"])
        n = len(episodes)
        acc = metrics["accuracy_vs_actions"]
        assert acc["fused"] == pytest.approx([v / n for v in fused_ok]), policy
        assert acc["most_confident"] == pytest.approx([v / n for v in confident_ok]), policy
        assert metrics["new_views_per_episode"] == pytest.approx(new_views / n)
        assert metrics["refused_actions"] == pytest.approx(refused / actions)
    # the tiny classifier's outputs depend on the view: the policies see different things,
    # and decide differently (with the full frame every policy scored the chance 33.3 %)
    assert len({round(h["cdiff"]["best"], 6) for h in summary["policies"].values()}) >= 5
    final = {p: round(h["accuracy_fused"], 6) for p, h in summary["policies"].items()}
    assert len(set(final.values())) >= 2 and max(final.values()) > 0.5, final
    assert summary["policies"]["agent"]["deployable"]
    assert not summary["policies"]["greedy"]["deployable"]

    # TensorBoard: validation per object, the hyperparameters, and the evaluation's numbers
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags: set[str] = set()
    plugins: set[str] = set()
    for events in (tiny_run / "agents" / "agent4-deployable" / "tensorboard").rglob("events.*"):
        acc = EventAccumulator(str(events))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
        with contextlib.suppress(KeyError):  # the evaluation's file has no hyperparameters
            plugins |= set(acc.PluginTagToContent("hparams"))
    assert {"validation/mean_cdiff", "validation_per_object/cdiff_00"} <= tags
    assert {"eval/accuracy_fused/agent", "eval/accuracy_fused/random"} <= tags
    assert "eval/agent_minus_random_fused" in tags and plugins

    assert main(["report", "--run", run]) == 0
    assert (tiny_run / "agents" / "validation.png").exists()
    md = (tiny_run / "report.md").read_text()
    assert "![validation curves](agents/validation.png)" in md
    for needle in ("Headline", "agent4-deployable (learned)", "Wall time", "deployable"):
        assert needle in md
    assert "uses label in its choice, simulator look-ahead" in md  # the oracle's row
    assert "uses label in its observation" in md  # agent4 (paper observation)
    # the numbers in the tables are the ones evaluated
    h = summary["policies"]["agent"]
    assert f"| objects | agent4-deployable (learned) | {100 * h['accuracy_fused']:.1f}" in md
    d = summary["agent_minus_policy_fused"]["random"]
    assert f"| {100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}," in md
    assert "paper, agent 5" not in md  # the paper's row belongs beside agent 5 only
    page = (tiny_run / "report.html").read_text()
    assert "data:image/png;base64," in page and "<table>" in page


def _retrain_in_place(path: Path) -> None:
    """Stand-in for retraining: the same agent with its actor's output shifted."""
    from stable_baselines3 import SAC

    model = SAC.load(path, device="cpu")
    with __import__("torch").no_grad():
        model.policy.actor.mu.bias.add_(0.5)
    model.save(path)


def test_report_puts_the_papers_row_beside_agent5_only(tiny_run: Path, tmp_path: Path):
    import shutil

    from nbv.evaluate.report import build_markdown

    src = tiny_run / "eval" / "agent4"
    if not (src / "summary.json").exists():
        pytest.skip("needs the evaluation of test_agent_evaluation_and_report")
    run = tmp_path / "r"
    for name, mode, obs in (
        ("agent4", "objects", "paper"),
        ("agent5", "robot", "paper"),
        ("agent5-deployable", "robot", "deployable"),
    ):
        shutil.copytree(src, run / "eval" / name)
        summary = json.loads((src / "summary.json").read_text())
        summary.update(agent=name, mode=mode, observation=obs)
        (run / "eval" / name / "summary.json").write_text(json.dumps(summary))
    md = build_markdown(run)
    agent4, rest = md.split("### agent5 (")
    agent5, deployable = rest.split("### agent5-deployable (")
    assert "paper, agent 5" not in agent4 and "paper, agent 5" not in deployable
    assert agent5.count("paper, agent 5, true-class confidence | 0.53 | 0.64 (+0.11)") == 1


def test_a_run_that_spells_c_diff_still_reports_and_evaluates(tiny_run: Path, tmp_path: Path):
    """Run folders made before ``c_diff`` became ``cdiff`` (steps.csv, metrics.json,
    summary.json): the report is the same, and their metrics are reused, not recomputed."""
    import shutil

    from nbv.evaluate.report import build_markdown

    if not (tiny_run / "eval" / "agent4" / "summary.json").exists():
        pytest.skip("needs the evaluation of test_agent_evaluation_and_report")
    old = shutil.copytree(tiny_run, tmp_path / "old")
    changed = 0
    for f in [*(old / "eval").rglob("*.json"), *(old / "eval").rglob("steps.csv")]:
        text = f.read_text()
        if f.name == "metrics.json":  # those runs predate the SHA-256 of steps.csv in them
            data = json.loads(text)
            data.pop("steps_sha256", None)
            text = json.dumps(data, indent=2) + "\n"
        f.write_text(text.replace('"cdiff"', '"c_diff"').replace("cdiff,", "c_diff,"))
        changed += f.read_text() != text
    assert changed >= 3
    assert build_markdown(old).replace(str(old), "R") == build_markdown(tiny_run).replace(
        str(tiny_run), "R"
    )
    before = (old / "eval" / "agent4" / "agent" / "metrics.json").read_text()
    assert main(["evaluate", "--agent", "agent4", "--run", str(old)]) == 0
    assert (old / "eval" / "agent4" / "agent" / "metrics.json").read_text() == before


def test_missing_prerequisites_are_clear(tmp_path: Path, capsys):
    run = str(tmp_path / "empty")
    assert (
        main(["classifier", "train", "--model", "objects", "--run", run, "--config", "tiny"]) == 2
    )
    err = capsys.readouterr().err
    assert "nbv dataset generate" in err and "Traceback" not in err
    assert main(["agent", "train", "--agent", "agent9", "--run", run]) == 2
    assert "agent1, agent2" in capsys.readouterr().err
    # a command that fails before any work leaves nothing behind, so the folder stays usable
    assert not (tmp_path / "empty").exists()
    fresh = tmp_path / "fresh"
    assert (
        main(["agent", "train", "--config", "tiny", "--agent", "agent5", "--run", str(fresh)]) == 2
    )
    assert "classifier" in capsys.readouterr().err
    assert not fresh.exists()
    fresh.mkdir()  # an existing empty folder stays, without a config
    assert main(["evaluate", "--config", "tiny", "--agent", "agent4", "--run", str(fresh)]) == 2
    assert fresh.is_dir() and not list(fresh.iterdir())
    from nbv.run import open_run

    open_run(fresh, "quick")  # another config is accepted


def test_study_tasks_run_each_stage_after_what_it_reads():
    from nbv.config import load_config
    from nbv.study import study_tasks

    tasks = study_tasks(load_config("quick"))
    names = [t.name for t in tasks]
    agents = ("agent4", "agent5", "agent4-deployable", "agent5-deployable")
    assert names == [
        "classifier objects",
        "classifier robot",
        "classifier robot_pre",
        "baselines agent4",  # one per scene mode: its agents share their baselines' episodes
        "baselines agent5",
        "classifier_evaluation",
        *(f"agent {a}" for a in agents),
        *(f"evaluation {a}" for a in agents),
    ]
    needs = {t.name: set(t.needs) for t in tasks}
    assert needs["classifier robot_pre"] == {"classifier objects"}
    assert needs["agent agent4-deployable"] == {"classifier objects"}
    assert needs["agent agent5-deployable"] == {"classifier robot_pre", "agent agent4-deployable"}
    assert needs["baselines agent5"] == {"classifier robot_pre"}  # beside the agents' training
    assert needs["evaluation agent5"] == {"agent agent5", "baselines agent5"}
    assert needs["evaluation agent5-deployable"] == {"agent agent5-deployable", "baselines agent5"}
    for i, task in enumerate(tasks):  # one job runs them in list order: a topological order
        assert set(task.needs) <= set(names[:i])


def _study_results(run: Path) -> dict[str, object]:
    """Everything a study measured, without its timings."""
    out: dict[str, object] = {
        "accuracy": json.loads((run / "classifiers" / "accuracy.json").read_text()),
    }
    for f in sorted((run / "eval").glob("*/summary.json")):
        out[str(f.relative_to(run))] = json.loads(f.read_text())
    for f in sorted((run / "eval").glob("*/*/steps.csv")):
        out[str(f.relative_to(run))] = f.read_text()
    for f in sorted((run / "agents").glob("*/validation.csv")):
        out[str(f.relative_to(run))] = f.read_text()
    return out


def test_reproduce_with_two_jobs_gives_the_same_study(tiny_run: Path, tmp_path: Path):
    import shutil

    runs = {}
    for jobs in (1, 2):  # both start from the tiny run's image sets and M(S_objects)
        runs[jobs] = shutil.copytree(tiny_run, tmp_path / f"jobs{jobs}")
        assert main(["reproduce", "--run", str(runs[jobs]), "--jobs", str(jobs)]) == 0
    one, two = _study_results(runs[1]), _study_results(runs[2])
    assert len(one) > 6 and one.keys() == two.keys()
    for key in one:
        assert one[key] == two[key], key
    from nbv.run import RunLayout

    layout = RunLayout(runs[2])  # the layout names what the study wrote
    for path in (
        layout.accuracy_json,
        layout.classifier("robot_pre").best,
        layout.classifier("objects").test_file("robot", "umap"),
        layout.classifier("robot").test_file("objects", "confusion", "csv"),
        layout.agent("agent4").best,
        layout.agent("agent4-deployable").validation,
        layout.agent("agent4").training,
        layout.validation_starts("objects"),
        layout.validation_figure,
        layout.evaluation("agent4").summary,
        layout.evaluation("agent4-deployable").metrics("random"),
        layout.evaluation("agent4").steps("agent"),
        layout.eval_starts("objects"),
        layout.report_md,
        layout.report_html,
    ):
        assert path.exists(), path
    assert [a.dir.name for a in layout.all_agents()] == ["agent4", "agent4-deployable"]
    wall = json.loads(layout.wall_time.read_text())
    assert set(wall) == {"reproduce_jobs2"}
    assert "with --jobs 2" in (runs[2] / "report.md").read_text()
    # a call that finds the study done (as a later `nbv sweep` does a finished seed) does no
    # stage's work and adds nothing to the study's times
    times = layout.timings.read_text(), layout.wall_time.read_text()
    assert main(["reproduce", "--run", str(runs[2]), "--jobs", "1"]) == 0
    assert (layout.timings.read_text(), layout.wall_time.read_text()) == times
    # one policy's episodes to redo: only that evaluation's stage and the call add time
    layout.evaluation("agent4").metrics("agent").unlink()
    assert main(["reproduce", "--run", str(runs[2]), "--jobs", "1"]) == 0
    before, after = json.loads(times[0]), json.loads(layout.timings.read_text())
    assert {k for k in after if after[k] != before.get(k)} == {"eval_agent4"}
    assert set(json.loads(layout.wall_time.read_text())) == {"reproduce_jobs2", "reproduce_jobs1"}


def test_reproduce_jobs_must_be_positive(tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--preset", "tiny", "--run", str(tmp_path / "r"), "--jobs", "0"])
    assert exc.value.code == 2
    assert "--jobs: invalid value '0' (allowed: an integer >= 1)" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_reproduce_tiny_end_to_end(tmp_path: Path):
    assert main(["reproduce", "--preset", "tiny", "--run", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "report.html").exists()


def test_classifier_table_confusion_and_umap(tiny_run: Path, capsys):
    run = str(tiny_run)
    assert main(["classifier", "train", "--model", "robot", "robot_pre", "--run", run]) == 0
    assert main(["classifier", "evaluate", "--run", run]) == 0
    acc = json.loads((tiny_run / "classifiers" / "accuracy.json").read_text())
    assert set(acc["models"]) == {"objects", "robot", "robot_pre"}
    assert acc["models"]["robot_pre"]["robot"]["paper"] == 55.11
    # above chance (1/3) on its own test set: the tiny preset's hand view shows the object
    assert acc["models"]["objects"]["objects"]["accuracy"] > 40
    md = (tiny_run / "classifiers" / "accuracy.md").read_text()
    assert "M_pre(S_robot)" in md and "(55.11)" in md
    for model in ("objects", "robot", "robot_pre"):
        for s in ("objects", "robot"):
            cm = np.loadtxt(
                tiny_run / "classifiers" / model / f"test_{s}_confusion.csv", delimiter=","
            )
            assert np.allclose(cm.sum(axis=1), 1.0)
            assert (tiny_run / "classifiers" / model / f"test_{s}_umap.png").exists()


def test_agent_trains_with_two_subprocess_envs(tiny_run: Path):
    assert (
        main(["agent", "train", "--agent", "agent3", "--n-envs", "2", "--run", str(tiny_run)]) == 0
    )
    training = json.loads((tiny_run / "agents" / "agent3" / "training.json").read_text())
    assert training["n_envs"] == 2 and training["steps"] >= 60
    import torch

    # agent.vec_env: auto = batched classification where the classifier runs on CUDA
    assert training["vec_env"] == ("batched" if torch.cuda.is_available() else "subprocess")


def test_a_fused_gain_agent_trains_overlapped_and_is_picked_by_its_fused_validation(
    tiny_run: Path, tmp_path: Path
):
    """env.reward=fused_gain with agent.select_by=auto: best_model.zip is the row with the best
    fused C_diff; agent.overlap trains with its env in a worker process; the report says both."""
    import shutil

    import yaml

    run = tmp_path / "run"
    for sub in ("images", "classifiers"):
        shutil.copytree(tiny_run / sub, run / sub)
    config = yaml.safe_load((tiny_run / "config.yaml").read_text())
    config["env"]["reward"] = "fused_gain"
    config["agent"]["overlap"] = True
    (run / "config.yaml").write_text(yaml.safe_dump(config))
    assert main(["agent", "train", "--agent", "agent3", "--run", str(run)]) == 0
    folder = run / "agents" / "agent3"
    training = json.loads((folder / "training.json").read_text())
    assert training["select_by"] == "fused_cdiff" and training["overlap"]
    assert training["vec_env"] == "subprocess" and training["steps"] == 60
    with (folder / "validation.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    fused = [float(r["fused_cdiff"]) for r in rows]
    best = rows[int(np.argmax(fused))]  # the first best row, as the callback keeps it
    assert training["best_validation_fused_cdiff"] == pytest.approx(max(fused))
    assert training["best_validation_mean_cdiff"] == pytest.approx(float(best["mean_cdiff"]))
    assert {"fused_cdiff", "cdiff_0"} <= set(
        json.loads((folder / "validation_random.json").read_text())
    )
    assert main(["report", "--run", str(run)]) == 0
    report = (run / "report.md").read_text()
    assert "best model picked by" in report and "| fused_cdiff |" in report


def test_report_across_seeds_needs_the_same_study(tiny_run: Path, tmp_path: Path, capsys):
    import shutil

    import yaml

    run = str(tiny_run)
    if not (tiny_run / "eval").exists():  # run alone, not after the tests that evaluate agent4
        if not (tiny_run / "agents" / "agent4" / "best_model.zip").exists():
            assert main(["agent", "train", "--agent", "agent4", "--run", run]) == 0
        assert main(["evaluate", "--agent", "agent4", "--run", run]) == 0
    other = tmp_path / "seed1"
    shutil.copytree(tiny_run, other)
    cfg = yaml.safe_load((other / "config.yaml").read_text())
    (other / "config.yaml").write_text(yaml.safe_dump({**cfg, "seed": 1}))
    assert main(["report", "--run", run, "--seeds", str(other)]) == 0
    assert "Across seeds" in (tiny_run / "report.md").read_text()
    # a seed's folder written before a key was added (config.ADDED_KEYS) is the same study
    older = {**cfg, "seed": 1, "classifier": dict(cfg["classifier"])}
    del older["classifier"]["finetune_lr"]
    (other / "config.yaml").write_text(yaml.safe_dump(older))
    assert main(["report", "--run", run, "--seeds", str(other)]) == 0
    (other / "config.yaml").write_text(yaml.safe_dump({**cfg, "seed": 1, "name": "other"}))
    assert main(["report", "--run", run, "--seeds", str(other)]) == 2
    assert "not the same study" in capsys.readouterr().err


def test_batched_vec_env_matches_subprocess_envs_and_trains(tiny_run: Path):
    """Views classified in one batch in the main process give the same transitions as envs
    that classify their own views; SAC trains on it (VecMonitor adds the episode statistics)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from nbv.config import load_config, with_overrides
    from nbv.env.factory import make_env_fn, make_vec_env

    # on the CPU: a batched forward on a GPU may differ from batch-1 forwards in the last bits
    cfg = with_overrides(
        load_config(str(tiny_run / "config.yaml")), "agent.n_envs=2", "classifier.device=cpu"
    )
    plain = SubprocVecEnv(
        [make_env_fn(cfg, tiny_run, 7 + 1000 * i, index=i) for i in range(2)], "spawn"
    )
    batched = make_vec_env(with_overrides(cfg, "agent.vec_env=batched"), tiny_run, 7)
    try:
        assert type(batched.venv).__name__ == "BatchedVecEnv"
        plain.seed(11)
        batched.seed(11)
        assert np.allclose(plain.reset(), batched.reset(), atol=1e-6)
        rng = np.random.default_rng(0)
        dones = refused = 0
        for _ in range(12):  # tiny: 5 steps per episode, so this crosses two auto-resets
            actions = rng.uniform(-1, 1, (2, 7)).astype(np.float32)
            oa, ra, da, ia = plain.step(actions)
            ob, rb, db, ib = batched.step(actions)
            assert np.allclose(oa, ob, atol=1e-6) and np.allclose(ra, rb, atol=1e-5)
            assert np.array_equal(da, db)
            for x, y in zip(ia, ib, strict=True):
                assert x["true_class"] == y["true_class"] and x["reachable"] == y["reachable"]
                assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
                assert ("terminal_observation" in x) == ("terminal_observation" in y)
                refused += not y["reachable"]
                if "terminal_observation" in x:
                    assert np.allclose(
                        x["terminal_observation"], y["terminal_observation"], atol=1e-6
                    )
            dones += int(da.sum())
        assert dones == 4
        assert refused > 0  # some steps sent no view to the batched forward
        assert [i["true_class"] for i in plain.reset_infos] == [
            i["true_class"] for i in batched.venv.reset_infos
        ]
        model = SAC("MlpPolicy", batched, learning_starts=10, batch_size=8, device="cpu", seed=0)
        model.learn(30)
        assert model.num_timesteps >= 30 and len(model.ep_info_buffer) > 0
    finally:
        plain.close()
        batched.close()


def test_image_sets_in_the_hand_view(tmp_path: Path):
    """`scene.camera.view=hand` reaches the image sets: the manifest says so, and in the
    object-only set every object sits at the image centre and fills more of it than in the
    full frame (the same poses)."""
    from nbv.data.generate import load_image_set
    from nbv.run import open_run
    from nbv.stages.images import generate_dataset

    filled = {}
    for view in ("full", "hand"):
        run, cfg = open_run(
            tmp_path / view,
            "tiny",
            ["dataset.poses=10", f"scene.camera.view={view}", "scene.camera.window_m=0.25"],
        )
        manifest = generate_dataset(cfg, run)
        assert manifest.view == view
        assert manifest.window_m == (0.25 if view == "hand" else None)
        images = load_image_set(run, "objects", cfg).images[np.arange(10 * 3)]
        dark = (images < 250).any(axis=3)  # object pixels (white background)
        filled[view] = dark.mean()
        if view == "hand":
            for mask in dark:
                ys, xs = np.nonzero(mask)
                assert abs(xs.mean() - 24) < 8 and abs(ys.mean() - 24) < 8
    assert filled["hand"] > 3 * filled["full"]


def _fake_stage(cfg: object, run: Path, task: object) -> None:
    """A stage for the scheduler tests: marks its start and end; ``boom`` fails, ``slow`` waits."""
    import os
    import time

    from nbv.errors import DataError

    name = task.arg  # type: ignore[attr-defined]
    (run / f"{name}.start").write_text(f"{time.time()} {os.getpid()}")
    if name == "boom":
        time.sleep(0.5)
        raise DataError("boom: the stage failed")
    time.sleep(30.0 if name == "slow" else 0.5)
    (run / f"{name}.end").write_text(str(time.time()))


def test_run_tasks_starts_each_task_after_its_needs_and_two_at_once(tmp_path: Path):
    from nbv.config import load_config
    from nbv.study import Task, run_tasks

    tasks = [
        Task("agent", "a"),
        Task("agent", "b"),
        Task("agent", "c", ("agent a",)),
        Task("evaluation", "d", ("agent c", "agent b", "agent elsewhere")),  # not in the list
    ]
    run_tasks(load_config("tiny"), tmp_path, tasks, jobs=2, work=_fake_stage)
    start = {t.arg: float((tmp_path / f"{t.arg}.start").read_text().split()[0]) for t in tasks}
    end = {t.arg: float((tmp_path / f"{t.arg}.end").read_text()) for t in tasks}
    assert start["c"] >= end["a"] and start["d"] >= max(end["b"], end["c"])
    assert start["b"] < end["a"]  # a and b ran at once


def test_a_failing_task_stops_the_others_at_once(tmp_path: Path):
    import os
    import time

    from nbv.config import load_config
    from nbv.errors import DataError
    from nbv.study import Task, run_tasks

    tasks = [Task("agent", "slow"), Task("agent", "boom"), Task("agent", "never", ("agent boom",))]
    t0 = time.monotonic()
    with pytest.raises(DataError, match="boom: the stage failed"):
        run_tasks(load_config("tiny"), tmp_path, tasks, jobs=2, work=_fake_stage)
    assert time.monotonic() - t0 < 20  # it did not wait for the 30 s task
    pid = int((tmp_path / "slow.start").read_text().split()[1])
    t0 = time.monotonic()
    while Path(f"/proc/{pid}").exists() and time.monotonic() - t0 < 10:
        time.sleep(0.05)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
    assert not Path(f"/proc/{pid}").exists(), "the other worker outlived the failed study"
    assert not (tmp_path / "slow.end").exists() and not (tmp_path / "never.start").exists()


def test_reproduce_checks_a_given_config_against_the_runs(tiny_run: Path, capsys):
    # a run keeps its config; naming another one is refused before any work, naming the key
    assert main(["reproduce", "--config", "quick", "--run", str(tiny_run), "--jobs", "1"]) == 2
    err = capsys.readouterr().err
    assert "run has" in err and "Traceback" not in err
