"""Crashes: kill -9 a tiny job at a random point, run the same command again, and get the same
result as an uninterrupted run."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

NBV = [sys.executable, "-m", "nbv.cli"]
CONFIG = [
    "--config",
    "tiny",
    "--set",
    "dataset.poses=60",
    "--set",
    "classifier.epochs=6",
    "--set",
    "agent.total_steps=120",
    # the tiny preset before it grew (48 px, width 0.5): these tests kill and resume, they need
    # no classifier that learns
    "--set",
    "scene.camera.size_px=32",
    "--set",
    "classifier.width=0.25",
    "--set",
    "classifier.batch_size=16",
]


def run_nbv(*args: str) -> None:
    subprocess.run([*NBV, *args], check=True, capture_output=True, timeout=300)


def kill_when(args: list[str], ready: Callable[[], bool], timeout_s: float = 120) -> bool:
    """Start ``nbv args``, SIGKILL it as soon as ``ready()``; False if it finished first."""
    proc = subprocess.Popen([*NBV, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < timeout_s:
            if ready():
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return True
            time.sleep(0.005)
        return False
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("ref") / "run"
    run_nbv("dataset", "generate", "--run", str(run), *CONFIG)
    run_nbv("classifier", "train", "--model", "objects", "--run", str(run))
    return run


def test_killed_image_generation_resumes_to_identical_bytes(reference: Path, tmp_path: Path):
    run = tmp_path / "run"
    k = random.Random().randint(1, 10)  # kill after k of the 12 chunks
    killed = kill_when(
        ["dataset", "generate", "--run", str(run), *CONFIG],
        lambda: len(list((run / "images" / "meta").glob("chunk_*.npz"))) >= k,
    )
    assert killed, "the job finished before it could be killed"
    run_nbv("dataset", "generate", "--run", str(run))
    for sub in ("objects", "robot", "meta"):
        ref = sorted((reference / "images" / sub).iterdir())
        got = sorted((run / "images" / sub).iterdir())
        assert [p.name for p in got] == [p.name for p in ref]
        for a, b in zip(ref, got, strict=True):
            assert a.read_bytes() == b.read_bytes(), b


def test_killed_classifier_training_resumes_to_identical_weights(reference: Path, tmp_path: Path):
    import shutil

    import torch

    run = tmp_path / "run"
    shutil.copytree(reference / "images", run / "images")
    shutil.copy(reference / "config.yaml", run / "config.yaml")
    k = random.Random().randint(1, 4)  # kill after k of 6 epochs
    history = run / "classifiers" / "objects" / "history.csv"
    killed = kill_when(
        ["classifier", "train", "--model", "objects", "--run", str(run)],
        lambda: history.exists() and len(history.read_text().splitlines()) > k,
    )
    assert killed
    run_nbv("classifier", "train", "--model", "objects", "--run", str(run))
    a = torch.load(reference / "classifiers" / "objects" / "best.pt", weights_only=False)["model"]
    b = torch.load(run / "classifiers" / "objects" / "best.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(
    ("n_envs", "overlap", "backend", "algorithm"),
    [
        (1, False, "sb3", "sac"),
        pytest.param(1, True, "sb3", "sac", id="overlapped"),
        pytest.param(1, False, "sbx", "sac", id="sbx"),
        pytest.param(1, True, "sbx", "sac", id="sbx-overlapped"),
        pytest.param(1, False, "sb3", "tqc", id="tqc"),
        pytest.param(1, False, "sbx", "crossq", id="sbx-crossq"),
        pytest.param(1, False, "sb3", "crossq", marks=pytest.mark.slow, id="crossq"),
        pytest.param(1, False, "sbx", "tqc", marks=pytest.mark.slow, id="sbx-tqc"),
        pytest.param(2, False, "sb3", "sac", marks=pytest.mark.slow, id="2-subprocess-envs"),
    ],
)
def test_killed_agent_training_resumes_bit_identically(
    reference: Path, tmp_path: Path, n_envs: int, overlap: bool, backend: str, algorithm: str
):
    """Killed after a checkpoint and run again, an agent ends where an uninterrupted one does:
    the same validation numbers to the last digit and the same weights (also with
    ``agent.overlap``, whose deferred update a checkpoint runs first, with SBX's SAC, and with
    TQC and CrossQ, whose batch statistics a checkpoint keeps)."""
    import json
    import shutil

    import yaml

    if backend == "sbx":
        pytest.importorskip("sbx")
    elif algorithm != "sac":
        pytest.importorskip("sb3_contrib")
    runs = {}
    for kind in ("whole", "killed"):
        run = runs[kind] = tmp_path / kind
        for sub in ("images", "classifiers"):
            shutil.copytree(reference / sub, run / sub)
        config = yaml.safe_load((reference / "config.yaml").read_text())
        config["agent"]["n_envs"] = n_envs
        config["agent"]["overlap"] = overlap
        config["agent"]["backend"] = backend
        config["agent"]["algorithm"] = algorithm
        (run / "config.yaml").write_text(yaml.safe_dump(config))
    state = runs["killed"] / "agents" / "agent4" / "checkpoint.json"
    train = ["agent", "train", "--agent", "agent4", "--run"]
    assert kill_when([*train, str(runs["killed"])], state.exists)
    assert json.loads(state.read_text())["num_timesteps"] < 120
    run_nbv(*train, str(runs["killed"]))
    run_nbv(*train, str(runs["whole"]))
    whole, killed = (runs[k] / "agents" / "agent4" for k in ("whole", "killed"))
    assert json.loads((killed / "training.json").read_text())["steps"] == 120
    assert json.loads((killed / "training.json").read_text())["backend"] == backend
    assert json.loads((killed / "training.json").read_text())["algorithm"] == algorithm
    assert json.loads(state.read_text())["num_timesteps"] == 120
    assert (killed / "validation.csv").read_text() == (whole / "validation.csv").read_text()
    a, b = (_agent_weights(d / "best_model.zip") for d in (whole, killed))
    assert a.keys() == b.keys() and a
    for key in a:
        assert np.array_equal(a[key], b[key]), key


def _agent_weights(path: Path) -> dict[str, np.ndarray]:
    """An agent file's weights as arrays, of either backend's format."""
    from nbv.agent.backend import file_algorithm, file_backend, sb3_class

    if file_backend(path) == "sbx":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if not k.startswith(("key/", "count/"))}
    state = sb3_class(file_algorithm(path, "x")).load(path, device="cpu").policy.state_dict()
    return {k: v.numpy() for k, v in state.items()}


def test_corrupted_chunk_and_checkpoint_give_clear_errors(reference: Path, tmp_path: Path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    chunk = run / "images" / "robot" / "chunk_00003.npy"
    chunk.write_bytes(chunk.read_bytes()[:100])
    proc = subprocess.run(
        [*NBV, "classifier", "train", "--model", "robot", "--run", str(run)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "chunk_00003.npy" in proc.stderr and "Traceback" not in proc.stderr
    ckpt = run / "classifiers" / "objects" / "last.pt"
    ckpt.write_bytes(b"garbage")
    proc = subprocess.run(
        [*NBV, "classifier", "train", "--model", "objects", "--run", str(run)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "last.pt" in proc.stderr and "Traceback" not in proc.stderr


def test_killed_evaluation_resumes_to_the_same_tables(reference: Path, tmp_path: Path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    run_nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    done = run / "eval" / "agent4"
    killed = kill_when(
        ["evaluate", "--agent", "agent4", "--run", str(run)],
        lambda: len(list(done.glob("*/metrics.json"))) >= 2,
    )
    assert killed
    run_nbv("evaluate", "--agent", "agent4", "--run", str(run))
    first = (done / "summary.json").read_text()
    shutil.rmtree(done)
    run_nbv("evaluate", "--agent", "agent4", "--run", str(run))  # uninterrupted, same start poses
    assert (done / "summary.json").read_text() == first


def test_an_arm_that_cannot_reach_the_box_is_a_clear_error(tmp_path: Path):
    proc = subprocess.run(
        [
            *NBV,
            "dataset",
            "generate",
            "--run",
            str(tmp_path / "r"),
            "--config",
            "tiny",
            "--set",
            "scene.box_min_m=[2.0, -0.05, -0.05]",
            "--set",
            "scene.box_max_m=[2.2, 0.05, 0.05]",
            "--set",
            "dataset.max_resample=5",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "may not reach the action box" in proc.stderr and "Traceback" not in proc.stderr
