"""The study end to end on the tiny preset, through the CLI, plus determinism of its artefacts."""

from __future__ import annotations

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
    from nbv.study import generate_dataset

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
    assert counts == [3 * 16, 3 * 2, 3 * 2]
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
    assert len(files) == 60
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
    assert (tiny_run / "agents" / "agent4" / "checkpoint" / "replay_buffer.pkl").exists()
    assert (tiny_run / "agents" / "validation.png").exists()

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
            "c_diff",
            "max_prob",
            "x",
            "qw",
            "p0",
        ):
            assert col in table[0]
        metrics = json.loads((steps.parent / "metrics.json").read_text())
        assert len(metrics["accuracy_vs_views"]["fused"]) == 4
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

    assert main(["report", "--run", run]) == 0
    md = (tiny_run / "report.md").read_text()
    for needle in ("68.39", "96.33", "0.53", "oracle", "Wall time"):
        assert needle in md
    page = (tiny_run / "report.html").read_text()
    assert "data:image/png;base64," in page and "<table>" in page


def test_missing_prerequisites_are_clear(tmp_path: Path, capsys):
    run = str(tmp_path / "empty")
    assert (
        main(["classifier", "train", "--model", "objects", "--run", run, "--config", "tiny"]) == 2
    )
    err = capsys.readouterr().err
    assert "nbv dataset generate" in err and "Traceback" not in err
    assert main(["agent", "train", "--agent", "agent9", "--run", run]) == 2
    assert "agent1, agent2" in capsys.readouterr().err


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


def test_report_across_seeds_needs_the_same_study(tiny_run: Path, tmp_path: Path, capsys):
    import shutil

    import yaml

    other = tmp_path / "seed1"
    shutil.copytree(tiny_run, other)
    cfg = yaml.safe_load((other / "config.yaml").read_text())
    (other / "config.yaml").write_text(yaml.safe_dump({**cfg, "seed": 1}))
    if not (tiny_run / "eval").exists():
        assert main(["evaluate", "--agent", "agent4", "--run", str(tiny_run)]) == 0
        shutil.copytree(tiny_run / "eval", other / "eval", dirs_exist_ok=True)
    assert main(["report", "--run", str(tiny_run), "--seeds", str(other)]) == 0
    assert "Across seeds" in (tiny_run / "report.md").read_text()
    (other / "config.yaml").write_text(yaml.safe_dump({**cfg, "seed": 1, "name": "other"}))
    assert main(["report", "--run", str(tiny_run), "--seeds", str(other)]) == 2
    assert "not the same study" in capsys.readouterr().err


def test_batched_vec_env_matches_subprocess_envs_and_trains(tiny_run: Path):
    """Views classified in one batch in the main process give the same transitions as envs
    that classify their own views; SAC trains on it (VecMonitor adds the episode statistics)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from nbv.agent.sac import make_env_fn, make_vec_env
    from nbv.config import load_config, with_overrides

    # on the CPU: a batched forward on a GPU may differ from batch-1 forwards in the last bits
    cfg = with_overrides(
        load_config(str(tiny_run / "config.yaml")), "agent.n_envs=2", "classifier.device=cpu"
    )
    plain = SubprocVecEnv([make_env_fn(cfg, tiny_run, 7 + 1000 * i) for i in range(2)], "spawn")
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
