"""``nbv sweep`` on Ray: the stages as Ray tasks with their resource requests and dependencies,
the per-seed numbers equal to ``nbv reproduce`` alone, a killed worker retried and resumed, and
a two-node cluster on one machine. The tests that start Ray are slow and need the ``[ray]``
extra (``pip install -e ".[ray]"; pytest -m slow tests/test_ray_sweep.py``)."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nbv.cli import main
from nbv.config import load_config
from nbv.errors import ConfigError, DataError
from nbv.ray_sweep import check_fits, stage_resources, submission_order, wants_gpu
from nbv.study import Task, study_tasks

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAS_RAY, reason='needs the [ray] extra (pip install -e ".[ray]")'
)
NBV = [sys.executable, "-m", "nbv.cli"]
# one agent keeps each tiny study short; the same settings in every run compared
SETS = ["--set", "reproduce.agents=[agent4-deployable]", "--set", "agent.total_steps=300"]


def _numbers(run: Path) -> dict[str, object]:
    out: dict[str, object] = {
        "accuracy": json.loads((run / "classifiers" / "accuracy.json").read_text())
    }
    for f in sorted((run / "eval").glob("*/summary.json")):
        out[str(f.relative_to(run))] = json.loads(f.read_text())
    for f in sorted((run / "agents").glob("*/validation.csv")):
        out[str(f.relative_to(run))] = f.read_text()
    return out


def _reproduce_alone(run: Path, seed: int) -> dict[str, object]:
    args = ["reproduce", "--config", "tiny", *SETS, "--set", f"seed={seed}"]
    assert main([*args, "--run", str(run), "--jobs", "1"]) == 0
    return _numbers(run)


# ----------------------------------------------------------------------------- without Ray
def test_each_stage_asks_for_what_it_uses():
    cfg = load_config("tiny", ["dataset.workers=3", "classifier.threads=2", "agent.n_envs=2"])
    assert stage_resources(cfg, "images", False) == {"num_cpus": 3, "num_gpus": 0}
    assert stage_resources(cfg, "classifier", False) == {"num_cpus": 2, "num_gpus": 0}
    assert stage_resources(cfg, "classifier", True) == {"num_cpus": 2, "num_gpus": 1}
    assert stage_resources(cfg, "agent", True) == {"num_cpus": 2, "num_gpus": 0.25}
    # agent.overlap: the updates run beside the environments, on a core of their own
    overlapped = load_config("tiny", ["agent.overlap=true"])
    assert stage_resources(overlapped, "agent", False) == {"num_cpus": 2, "num_gpus": 0}
    assert stage_resources(cfg, "evaluation", False) == {"num_cpus": 1, "num_gpus": 0}
    # classifier.threads 0 (all cores) asks for one; a CPU classifier asks for no GPU
    cpu = load_config("tiny", ["classifier.threads=0", "classifier.device=cpu"])
    assert stage_resources(cpu, "classifier", True) == {"num_cpus": 1, "num_gpus": 0}
    assert wants_gpu("cuda:1", False) and wants_gpu("auto", True) and not wants_gpu("auto", False)
    for task in study_tasks(cfg):  # every stage of the study has a request
        assert stage_resources(cfg, task.kind, False)["num_cpus"] >= 1
    with pytest.raises(ValueError, match="unknown stage"):
        stage_resources(cfg, "painting", False)


def test_stages_are_handed_to_ray_after_what_they_read_from():
    cfg = load_config("tiny", ["reproduce.agents=[agent4, agent5]"])  # agent5 starts from agent4
    tasks = study_tasks(cfg)
    for listed in (tasks, tasks[::-1]):
        order = [t.name for t in submission_order(listed)]
        assert sorted(order) == sorted(t.name for t in tasks)
        for task in tasks:
            assert all(order.index(n) < order.index(task.name) for n in task.needs)
    loop = [Task("agent", "a", ("agent b",)), Task("agent", "b", ("agent a",))]
    with pytest.raises(ValueError, match="wait for each other"):
        submission_order(loop)


def test_a_stage_that_fits_no_node_is_refused_naming_its_key():
    cfg = load_config("tiny", ["dataset.workers=2"])
    check_fits(cfg, [{"CPU": 2.0}, {"CPU": 1.0}], False)
    with pytest.raises(ConfigError, match=r"dataset.workers: invalid value 2 .*at most 1"):
        check_fits(cfg, [{"CPU": 1.0}, {"CPU": 1.0}], False)
    gpu = load_config("tiny", ["classifier.device=cuda"])
    with pytest.raises(ConfigError, match="classifier.device: invalid value 'cuda'"):
        check_fits(gpu, [{"CPU": 8.0}], False)
    check_fits(gpu, [{"CPU": 8.0, "GPU": 1.0}], True)
    overlapped = load_config("tiny", ["agent.overlap=true"])
    with pytest.raises(ConfigError, match=r"agent.n_envs \(\+1 with agent.overlap\): invalid"):
        check_fits(overlapped, [{"CPU": 1.0}], False)


def test_ray_sweep_arguments_are_checked_before_any_work(tmp_path: Path, capsys):
    runs = tmp_path / "sweep"
    base = ["sweep", "--config", "tiny", "--runs", str(runs), "--seeds", "0"]
    assert main([*base, "--local-sequential", "--address", "auto"]) == 2
    assert "--address" in capsys.readouterr().err
    if HAS_RAY:
        assert main([*base, "--jobs", "2"]) == 2
        assert "--jobs" in capsys.readouterr().err
        assert main([*base, "--address", "not an address"]) == 2
        assert "ray://HOST:PORT" in capsys.readouterr().err
        # nothing listens there: nbv's own check answers (Ray would retry for minutes)
        assert main([*base, "--address", "127.0.0.1:1"]) == 2
        assert "cannot reach a Ray cluster" in capsys.readouterr().err
    else:
        assert main(base) == 2
        assert "Ray is not installed" in capsys.readouterr().err
    assert not runs.exists()


@needs_ray
def test_a_node_that_cannot_see_the_run_folder_says_so(tmp_path: Path):
    from nbv.ray_sweep import run_stage

    with pytest.raises(DataError, match="storage every node sees"):
        run_stage(load_config("tiny"), str(tmp_path / "elsewhere"), Task("images"))


# ----------------------------------------------------------------------------- on a local Ray
@needs_ray
@pytest.mark.slow  # two tiny seeds on Ray and one alone: about three minutes on 2 cores
def test_a_ray_sweep_is_reproduce_per_seed(tmp_path: Path):
    runs = tmp_path / "sweep"
    args = ["sweep", "--config", "tiny", *SETS, "--seeds", "0", "1", "--runs", str(runs)]
    assert main(args) == 0
    tasks = json.loads((runs / "sweep_tasks.json").read_text())["tasks"]
    cfg = load_config("tiny", ["reproduce.agents=[agent4-deployable]"])
    stages = {"images", *(t.name for t in study_tasks(cfg)), "report"}
    assert {(t["seed"], t["stage"]) for t in tasks} == {(s, n) for s in (0, 1) for n in stages}
    md = (runs / "report.md").read_text()
    assert "over 2 runs (seeds)" in md and (runs / "report.html").exists()
    assert _numbers(runs / "seed-1") == _reproduce_alone(tmp_path / "alone", 1)
    assert _numbers(runs / "seed-0") != _numbers(runs / "seed-1")


def _processes() -> list[tuple[int, int, str]]:
    """(pid, parent pid, command line with spaces) of every process; Ray names a worker process
    ``ray::<task name>`` while it runs a task."""
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        out.append((int(pid), int(stat.rsplit(")", 1)[1].split()[1]), cmdline.strip()))
    return out


def _ray_worker(title: str) -> int | None:
    """The pid of the Ray worker process running the task named ``title``, or None."""
    return next((pid for pid, _, cmd in _processes() if cmd == f"ray::{title}"), None)


@needs_ray
@pytest.mark.slow  # one tiny seed on Ray, killed and retried, and one alone: about two minutes
def test_a_killed_worker_is_retried_and_the_stage_resumes_to_the_same_numbers(tmp_path: Path):
    runs = tmp_path / "sweep"
    proc = subprocess.Popen(
        [*NBV, "sweep", "--config", "tiny", *SETS, "--seeds", "0", "--runs", str(runs)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    state = runs / "seed-0" / "agents" / "agent4-deployable" / "checkpoint.json"
    killed = None
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < 300 and killed is None:
            if state.exists() and json.loads(state.read_text())["num_timesteps"] < 300:
                killed = _ray_worker("seed-0 agent agent4-deployable")
                if killed is not None:
                    os.kill(killed, signal.SIGKILL)
            time.sleep(0.01)
        assert killed is not None, "the agent finished before its worker could be killed"
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    tasks = json.loads((runs / "sweep_tasks.json").read_text())["tasks"]
    agent = [t for t in tasks if t["stage"] == "agent agent4-deployable"]
    assert len(agent) == 1 and agent[0]["pid"] != killed  # the retry ran in another worker
    assert _numbers(runs / "seed-0") == _reproduce_alone(tmp_path / "alone", 0)


def _doomed_stage(marker: str) -> tuple[int, int, str] | None:
    """(raylet pid, worker pid, stage) of a stage running on the node started with the custom
    resource ``marker``, or None."""
    procs = _processes()
    raylets = {pid for pid, _, cmd in procs if "raylet/raylet" in cmd and marker in cmd}
    for pid, parent, cmd in procs:
        if parent in raylets and cmd.startswith("ray::seed-"):
            return parent, pid, cmd.removeprefix("ray::").split(" ", 1)[1]
    return None


@needs_ray
@pytest.mark.slow  # a two-node cluster on this machine, three tiny sweeps: about five minutes
def test_a_two_node_cluster_runs_stages_on_both_nodes_and_survives_losing_one(tmp_path: Path):
    import socket
    import tempfile

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray = [str(Path(sys.executable).parent / "ray")]
    # a short folder of its own: Ray's sockets live there, and socket paths hold ~100 bytes
    env = {**os.environ, "RAY_TMPDIR": tempfile.mkdtemp(prefix="nbv-ray-", dir="/tmp")}
    start = [*ray, "start", "--num-cpus", "1", "--disable-usage-stats"]
    start += ["--node-ip-address", "127.0.0.1"]
    sweep = [*NBV, "sweep", "--config", "tiny", *SETS, "--set", "dataset.workers=1"]
    sweep += ["--address", f"127.0.0.1:{port}"]
    marker = "nbv_test_doomed"
    try:
        head = [*start, "--head", "--port", str(port), "--include-dashboard", "false"]
        proc = subprocess.run(head, capture_output=True, text=True, env=env, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        worker = [*start, "--address", f"127.0.0.1:{port}", "--resources", f'{{"{marker}": 1}}']
        proc = subprocess.run(worker, capture_output=True, text=True, env=env, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        # 1. two seeds: stages on both nodes
        runs = tmp_path / "sweep"
        cmd = [*sweep, "--seeds", "0", "1", "--runs", str(runs)]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
        assert proc.returncode == 0, proc.stderr[-2000:]
        tasks = json.loads((runs / "sweep_tasks.json").read_text())["tasks"]
        assert len({t["node_id"] for t in tasks}) == 2
        # 2. the second node is lost (its raylet and the stage it runs killed) mid-sweep: Ray
        # runs the stage again on the head node, and it resumes to the same numbers
        lost = tmp_path / "lost"
        job = subprocess.Popen(
            [*sweep, "--seeds", "0", "--runs", str(lost)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        victim = None
        t0 = time.monotonic()
        try:
            while job.poll() is None and victim is None and time.monotonic() - t0 < 300:
                victim = _doomed_stage(marker)
                time.sleep(0.02)
            assert victim is not None, "no stage ran on the second node"
            time.sleep(0.3)  # mid-way
            doomed = [pid for pid, parent, _ in _processes() if parent == victim[0]]
            for pid in (victim[0], *doomed):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            _, err = job.communicate(timeout=900)
        finally:
            if job.poll() is None:
                job.kill()
        assert job.returncode == 0, err[-2000:]
    finally:
        subprocess.run([*ray, "stop", "--force"], capture_output=True, env=env, timeout=120)
    assert _numbers(lost / "seed-0") == _numbers(runs / "seed-0")
    tasks = json.loads((lost / "sweep_tasks.json").read_text())["tasks"]
    again = [t for t in tasks if t["stage"] == victim[2]]
    assert len(again) == 1 and again[0]["pid"] != victim[1]  # run again, elsewhere
