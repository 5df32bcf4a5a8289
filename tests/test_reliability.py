"""Faults and bad input: all-or-nothing agent checkpoints, no code from pickles, checksummed
image chunks, advice that works when followed, one-line errors, safe names, file modes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from nbv.cli import main
from nbv.config import with_overrides
from nbv.errors import DataError

NBV = [sys.executable, "-m", "nbv.cli"]


def _copy_run(tiny_run: Path, tmp_path: Path) -> Path:
    """A copy of the tiny run's config, image sets and classifiers in ``tmp_path / "run"``."""
    run = tmp_path / "run"
    for sub in ("images", "classifiers"):
        shutil.copytree(tiny_run / sub, run / sub)
    shutil.copy(tiny_run / "config.yaml", run / "config.yaml")
    return run


def _agent_run(tiny_run: Path, tmp_path: Path) -> Path:
    """A copy of the tiny run with agent4 trained (60 steps, checkpoints at 30 and 60)."""
    run = _copy_run(tiny_run, tmp_path)
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 0
    return run


def _nbv(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*NBV, *args], capture_output=True, text=True, timeout=300)


def test_agent_checkpoint_is_all_or_nothing(tiny_run: Path, tmp_path: Path):
    run = _agent_run(tiny_run, tmp_path)
    out = run / "agents" / "agent4"
    state = json.loads((out / "checkpoint.json").read_text())
    assert state["num_timesteps"] == 60 and state["folder"] == "checkpoints/step_000000060"
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_000000060"]
    assert sorted(p.name for p in (out / "checkpoints" / "step_000000060").iterdir()) == [
        "generators.json",
        "model.zip",
        "replay_buffer.npz",
    ]
    # killed between the two files of the next checkpoint: model.zip written, the buffer and
    # checkpoint.json not; the rerun (in another process) resumes from step 60 and finishes
    partial = out / "checkpoints" / "step_000000090"
    partial.mkdir()
    shutil.copy(out / "checkpoints" / "step_000000060" / "model.zip", partial / "model.zip")
    (out / "training.json").unlink()
    proc = _nbv(
        "agent", "train", "--agent", "agent4", "--run", str(run), "--set", "agent.total_steps=120"
    )
    # the run's config holds 60 steps: a longer run is another config
    assert proc.returncode == 2 and "another config" in proc.stderr
    cfg_text = (run / "config.yaml").read_text().replace("total_steps: 60", "total_steps: 120")
    (run / "config.yaml").write_text(cfg_text)
    proc = _nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    assert proc.returncode == 0, proc.stderr
    assert "resuming at step 60" in proc.stdout
    assert json.loads((out / "training.json").read_text())["steps"] == 120
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_000000120"]


def test_finished_agent_reruns_without_loading_anything(tiny_run: Path, tmp_path: Path):
    run = _agent_run(tiny_run, tmp_path)
    folder = run / "agents" / "agent4" / "checkpoints" / "step_000000060"
    (folder / "model.zip").write_bytes(b"not a zip")  # would fail if it were loaded
    (folder / "replay_buffer.npz").write_bytes(b"not an npz")
    proc = _nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    assert proc.returncode == 0 and "already trained (60 steps)" in proc.stdout, proc.stderr


def test_a_checkpoint_at_the_last_step_without_summary_finishes(tiny_run: Path, tmp_path: Path):
    """Killed after the final checkpoint, before training.json: the rerun validates nothing new
    and writes the summary (it used to fail: SAC has no logger before learn())."""
    run = _agent_run(tiny_run, tmp_path)
    (run / "agents" / "agent4" / "training.json").unlink()
    state_path = run / "agents" / "agent4" / "checkpoint.json"
    state = json.loads(state_path.read_text())
    state["validation"] = state["validation"][:1]  # its last validation lost too
    state_path.write_text(json.dumps(state))
    proc = _nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((run / "agents" / "agent4" / "training.json").read_text())["steps"] == 60


def test_a_crafted_replay_buffer_runs_no_code(tiny_run: Path, tmp_path: Path):
    run = _agent_run(tiny_run, tmp_path)
    out = run / "agents" / "agent4"
    (out / "training.json").unlink()
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (os.system, (f"touch {marker}",))

    buffer = out / "checkpoints" / "step_000000060" / "replay_buffer.npz"
    np.savez(buffer, observations=np.array([Evil()], dtype=object))
    from nbv.io import file_sha256

    state = json.loads((out / "checkpoint.json").read_text())
    state["sha256"]["replay_buffer.npz"] = file_sha256(buffer)  # the attacker fixes the hash
    (out / "checkpoint.json").write_text(json.dumps(state))
    proc = _nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    assert proc.returncode == 2
    assert "replay_buffer.npz" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists()


def _craft_zip(path: Path, marker: Path) -> None:
    """Replace one of the cloudpickled values in an SB3 zip's ``data`` by a payload that would
    create ``marker`` when unpickled (what SB3's load does with every such value)."""
    import base64
    import pickle
    import zipfile

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (os.system, (f"touch {marker}",))

    with zipfile.ZipFile(path) as z:
        entries = {name: z.read(name) for name in z.namelist()}
    data = json.loads(entries["data"])
    data["lr_schedule"] = {":serialized:": base64.b64encode(pickle.dumps(Evil())).decode()}
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, raw in entries.items():
            z.writestr(name, raw)


def test_a_crafted_agent_zip_runs_no_code(tiny_run: Path, tmp_path: Path, capsys):
    """A model.zip (resumed by `nbv agent train`) or best_model.zip (evaluated by `nbv
    evaluate` and `nbv reproduce`) whose data holds a pickle payload: SB3's own load runs it;
    nbv refuses it in one line and nothing runs."""
    from stable_baselines3 import SAC

    from nbv.io import file_sha256

    run = _agent_run(tiny_run, tmp_path)
    out = run / "agents" / "agent4"
    marker = tmp_path / "pwned"
    best = out / "best_model.zip"
    _craft_zip(best, marker)
    SAC.load(best)  # what made it dangerous: stable-baselines3 alone runs the payload
    assert marker.exists()
    marker.unlink()
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "best_model.zip" in err and "never saves" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()
    # the checkpoint a resume reads, its hash fixed by the attacker
    (out / "training.json").unlink()
    model = out / "checkpoints" / "step_000000060" / "model.zip"
    _craft_zip(model, marker)
    state = json.loads((out / "checkpoint.json").read_text())
    state["sha256"]["model.zip"] = file_sha256(model)
    (out / "checkpoint.json").write_text(json.dumps(state))
    proc = _nbv("agent", "train", "--agent", "agent4", "--run", str(run))
    assert proc.returncode == 2
    assert "model.zip" in proc.stderr and "never saves" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not marker.exists()


def _rewrite_zip(path: Path, change: Any) -> None:
    import zipfile

    with zipfile.ZipFile(path) as z:
        entries = {name: z.read(name) for name in z.namelist()}
    change(entries)
    with zipfile.ZipFile(path, "w") as z:
        for name, raw in entries.items():
            z.writestr(name, raw)


def test_a_crafted_agent_zip_cannot_import_or_reach_anything_either(
    tiny_run: Path, tmp_path: Path, monkeypatch, capsys
):
    """Plain JSON can do harm too: SB3's load puts every key of ``data`` on the model and
    builds an ``env`` key with gym.make, which imports the module an id names; and it follows
    every name in pytorch_variables.pth as an attribute path. Each is refused in one line."""
    import io

    import torch

    run = _agent_run(tiny_run, tmp_path)
    best = run / "agents" / "agent4" / "best_model.zip"
    good = best.read_bytes()
    marker = tmp_path / "imported"
    (tmp_path / "mods").mkdir()
    (tmp_path / "mods" / "nbv_planted.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path / "mods"))

    def env_key(entries: dict[str, bytes]) -> None:
        data = json.loads(entries["data"])
        data["env"] = "nbv_planted:X-v0"
        entries["data"] = json.dumps(data).encode()

    def variables(entries: dict[str, bytes]) -> None:
        buf = io.BytesIO()
        torch.save({"policy.actor.mu.weight": torch.zeros(1)}, buf)
        entries["pytorch_variables.pth"] = buf.getvalue()

    def entry(entries: dict[str, bytes]) -> None:
        entries["extra.pth"] = b"x"

    def object_in_plain(entries: dict[str, bytes]) -> None:
        data = json.loads(entries["data"])
        data["replay_buffer_kwargs"] = {"x": {":serialized:": "gAR9lC4="}}
        entries["data"] = json.dumps(data).encode()

    for change, says in (
        (env_key, "holds the key 'env'"),
        (variables, "pytorch_variables.pth names 'policy.actor.mu.weight'"),
        (entry, "holds the entry 'extra.pth'"),
        (object_in_plain, "value 'replay_buffer_kwargs' is not plain data"),
    ):
        best.write_bytes(good)
        _rewrite_zip(best, change)
        capsys.readouterr()
        assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 2
        err = capsys.readouterr().err
        assert says in err and "never saves" in err and len(err.strip().splitlines()) == 1
        assert not marker.exists()
    best.write_bytes(good)
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 0


def test_damaged_checkpoint_files_are_one_line_errors(tiny_run: Path, tmp_path: Path, capsys):
    run = _agent_run(tiny_run, tmp_path)
    out = run / "agents" / "agent4"
    (out / "training.json").unlink()
    buffer = out / "checkpoints" / "step_000000060" / "replay_buffer.npz"
    buffer.write_bytes(buffer.read_bytes()[:50])
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "does not match checkpoint.json" in err and "delete" in err
    (out / "checkpoint.json").write_text("{")
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 2
    assert "checkpoint.json" in capsys.readouterr().err
    (out / "checkpoint.json").unlink()  # the advice: delete it -> trains again from scratch
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 0


def test_replay_buffer_round_trip_and_shape_check(tmp_path: Path):
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

    from nbv.agent.checkpoint import load_replay_buffer, save_replay_buffer

    obs, act = spaces.Box(-1, 1, (9,)), spaces.Box(-1, 1, (7,))
    a = ReplayBuffer(50, obs, act, device="cpu")
    rng = np.random.default_rng(0)
    for _ in range(7):
        a.add(
            rng.random((1, 9)),
            rng.random((1, 9)),
            rng.random((1, 7)),
            rng.random(1),
            np.array([False]),
            [{}],
        )
    save_replay_buffer(a, tmp_path / "b.npz")
    b = ReplayBuffer(50, obs, act, device="cpu")
    load_replay_buffer(b, tmp_path / "b.npz")
    assert (b.pos, b.full) == (7, False)
    for k in ("observations", "next_observations", "actions", "rewards", "dones"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    other = ReplayBuffer(50, spaces.Box(-1, 1, (4,)), act, device="cpu")
    with pytest.raises(DataError, match="does not fit"):
        load_replay_buffer(other, tmp_path / "b.npz")


def test_damaged_image_chunk_advice_works(tiny_run: Path, tmp_path: Path, capsys):
    from nbv.data.generate import load_image_set
    from nbv.run import open_run

    run = tmp_path / "run"
    shutil.copytree(tiny_run / "images", run / "images")
    shutil.copy(tiny_run / "config.yaml", run / "config.yaml")
    _, cfg = open_run(run)
    chunk = run / "images" / "robot" / "chunk_00002.npy"
    good = chunk.read_bytes()
    damaged = bytearray(good)
    damaged[-10:] = b"0123456789"  # garbage after the header: the same size, other pixels
    chunk.write_bytes(bytes(damaged))
    with pytest.raises(
        DataError, match=r"chunk_00002.npy does not match its checksum.*dataset generate"
    ):
        load_image_set(run, "robot", cfg)
    assert main(["dataset", "generate", "--run", str(run)]) == 0  # the advice, followed
    assert chunk.read_bytes() == good
    assert len(load_image_set(run, "robot", cfg).labels) > 0
    chunk.unlink()
    with pytest.raises(DataError, match="chunk_00002.npy is missing"):
        load_image_set(run, "robot", cfg)


def test_a_deleted_best_checkpoint_is_restored_from_last(tiny_run: Path, tmp_path: Path, capsys):
    import torch

    run = _copy_run(tiny_run, tmp_path)
    best = run / "classifiers" / "objects" / "best.pt"
    before = torch.load(best, weights_only=True)["model"]
    best.write_bytes(best.read_bytes()[:100])  # truncated: the error says to delete it
    from nbv.classifier import Predictor

    with pytest.raises(DataError, match="delete it"):
        Predictor.from_checkpoint(best)
    best.unlink()
    assert main(["classifier", "train", "--model", "objects", "--run", str(run)]) == 0
    after = torch.load(best, weights_only=True)["model"]
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_files_follow_the_umask_and_temp_names_are_unique(tmp_path: Path, monkeypatch):
    import nbv.io
    from nbv.io import atomic_save_with, atomic_write_text

    old = os.umask(0o022)
    try:
        monkeypatch.setattr(nbv.io, "_FILE_MODE", nbv.io._file_mode())  # read at import
    finally:
        os.umask(old)
    atomic_write_text(tmp_path / "a.txt", "x")
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644  # mkstemp alone gives 0600
    seen: list[Path] = []

    def writer(p: Path) -> None:
        seen.append(p)
        p.write_text("y")

    atomic_save_with(tmp_path / "b.png", writer)
    atomic_save_with(tmp_path / "b.png", writer)
    assert seen[0] != seen[1] and all(p.suffix == ".png" for p in seen)
    assert (tmp_path / "b.png").stat().st_mode & 0o777 == 0o644


def test_class_names_from_files_cannot_leave_the_output_folder(tiny_run: Path, tmp_path: Path):
    from nbv.io import safe_name

    assert safe_name("../../x") == "_.._x"
    assert safe_name("Object_01") == "Object_01" and safe_name("..") == "_"
    run = tmp_path / "run"
    shutil.copytree(tiny_run / "images", run / "images")
    shutil.copy(tiny_run / "config.yaml", run / "config.yaml")
    manifest = json.loads((run / "images" / "manifest.json").read_text())
    manifest["class_names"][0] = "../../escaped"
    (run / "images" / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "png" / "inner"
    assert main(["dataset", "export-png", "--run", str(run), "--out", str(out)]) == 0
    written = [p for p in tmp_path.rglob("*.png")]
    assert written and all(out in p.parents for p in written)


def test_report_escapes_names(tmp_path: Path):
    from nbv.evaluate.report import write_report
    from nbv.run import open_run

    run, _ = open_run(tmp_path / "<img src=x onerror=alert(1)>", "tiny")
    _, page = write_report(run)
    assert "<img src=x onerror" not in page.read_text()


def test_os_errors_and_damaged_files_are_one_line(tmp_path: Path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["dataset", "generate", "--config", "tiny", "--run", str(blocker / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "cannot write" in err
    from nbv.run import open_run
    from nbv.stages import record_time

    run, _ = open_run(tmp_path / "r", "tiny")
    (run / "timings.json").write_text("{garbage")
    with pytest.raises(DataError, match="timings.json"):
        record_time(run, "x", 1.0)


def test_a_killed_stage_keeps_its_seconds(tmp_path: Path):
    """A stage's seconds are kept while it runs (``timings.pending.json``), so a call killed
    with -9 (a lost machine) loses at most one beat of them: the call that resumes the stage
    adds them to ``timings.json``, also when it finds the killed call had done the work. A call
    refused before its first beat, or one that finds the stage done, leaves no file."""
    from nbv.run import pending_times
    from nbv.stages import StageClock

    run = tmp_path / "r"
    run.mkdir()
    timings, pending = run / "timings.json", pending_times(run / "timings.json")
    code = (
        "import sys, time; from pathlib import Path; from nbv.stages import StageClock\n"
        "with StageClock(Path(sys.argv[1]), sys.argv[2], every=0.05):\n    time.sleep(60)\n"
    )

    proc = subprocess.Popen([sys.executable, "-c", code, str(run), "agent_a"])
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            kept = json.loads(pending.read_text()) if pending.exists() else {}
            if max(kept.get("agent_a", {}).values(), default=0.0) >= 0.5:
                break
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait()
    (seconds,) = json.loads(pending.read_text())["agent_a"].values()
    assert seconds >= 0.5 and not timings.exists()
    with StageClock(run, "agent_a") as clock:
        clock.worked()
    assert seconds <= json.loads(timings.read_text())["agent_a"] < seconds + 1.0
    assert not pending.exists()
    pending.write_text(json.dumps({"agent_b": {"1-2": 7.5}}))  # killed after the work was done
    with StageClock(run, "agent_b"):  # the resuming call finds the stage done: still counted
        pass
    assert json.loads(timings.read_text())["agent_b"] == 7.5 and not pending.exists()
    before = timings.read_text()
    with StageClock(run, "agent_b"):  # done, nothing pending: nothing changes
        pass
    with pytest.raises(DataError), StageClock(run, "agent_c"):  # refused before any work
        raise DataError("not trained")
    assert timings.read_text() == before and not pending.exists()
    with pytest.raises(KeyboardInterrupt), StageClock(run, "agent_c", every=0.02):
        time.sleep(0.2)
        raise KeyboardInterrupt  # Ctrl-C after its first beats: all its seconds stay pending
    assert list(json.loads(pending.read_text())["agent_c"].values())[0] >= 0.2
    pending.write_text("{garbage")  # damaged bookkeeping is started again, never an error
    with StageClock(run, "agent_c") as clock:
        clock.worked()
    assert "agent_c" in json.loads(timings.read_text()) and not pending.exists()


def test_a_stage_result_file_is_read_back_checked(tiny_run: Path, tmp_path: Path, capsys):
    """Every stage's JSON result goes through its record: the same record back, a file from an
    earlier version without the newer keys loads with their defaults, and a damaged or foreign
    file is a one-line error naming it, also through the CLI."""
    from nbv.results import ImageSetManifest

    path = tiny_run / "images" / "manifest.json"
    manifest = ImageSetManifest.load(path)
    assert manifest.images_per_set == manifest.poses * 3 and manifest.sets == ["objects", "robot"]
    copy = tmp_path / "manifest.json"
    manifest.to_json(copy)
    assert copy.read_bytes() == path.read_bytes()
    data = json.loads(path.read_text())
    older = {k: v for k, v in data.items() if k not in ("view", "window_m")}
    copy.write_text(json.dumps(older))
    assert ImageSetManifest.load(copy) == ImageSetManifest(**{**older, "view": "full"})
    for bad in ({**data, "extra": 1}, {k: v for k, v in data.items() if k != "chunks"}, [1]):
        copy.write_text(json.dumps(bad))
        with pytest.raises(DataError, match="image-set manifest .* is damaged"):
            ImageSetManifest.load(copy)
    run = shutil.copytree(tiny_run, tmp_path / "run")
    (run / "images" / "manifest.json").write_text(json.dumps({"sets": ["objects"]}))
    assert main(["classifier", "train", "--model", "robot", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "manifest.json" in err and "Traceback" not in err


def test_sigterm_is_an_interruption(tmp_path: Path):
    run = tmp_path / "r"
    proc = subprocess.Popen(
        [
            *NBV,
            *("dataset", "generate", "--config", "tiny", "--run", str(run)),
            *("--set", "dataset.workers=2", "--set", "dataset.poses=200"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    t0 = time.monotonic()
    while not (run / "images" / "meta").exists() and time.monotonic() - t0 < 60:
        time.sleep(0.01)
    workers = [int(p) for p in children.read_text().split()]  # the pool (and its helpers)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the job finished before the signal arrived")
    assert proc.returncode == 130
    assert "interrupted; run the same command again to resume" in err
    assert len(workers) >= 2
    t0 = time.monotonic()
    alive = workers
    while alive and time.monotonic() - t0 < 10:  # orphans would run on to the end of the set
        alive = [p for p in workers if Path(f"/proc/{p}").exists()]
        time.sleep(0.05)
    assert not alive, f"worker processes {alive} outlived the interrupted job"
    made = len(list((run / "images" / "meta").glob("chunk_*.npz")))
    assert made < 30, "the workers went on to make the whole set (40 chunks) after the signal"
    assert main(["dataset", "generate", "--run", str(run)]) == 0


def test_a_config_from_a_run_is_checked_like_a_new_one(tiny_run: Path):
    from nbv.config import load_config
    from nbv.errors import ConfigError

    cfg = load_config("tiny")
    with pytest.raises(ConfigError, match="agent.buffer_size"):
        with_overrides(cfg, "agent.buffer_size=100000000000")


def test_a_second_process_on_a_run_folder_is_refused(tmp_path: Path):
    from nbv.run import RunLock, open_run

    run, _ = open_run(tmp_path / "r", "tiny")
    lock = RunLock(run)  # as a running `nbv` command holds it
    try:
        proc = _nbv("report", "--run", str(run))
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert f"in use by another nbv process (pid {os.getpid()}" in proc.stderr
    finally:
        lock.release()
    proc = _nbv("report", "--run", str(run))
    assert proc.returncode == 0, proc.stderr


def test_open_meshes_in_a_folder_are_refused(tmp_path: Path):
    from nbv.objects import boxes_to_mesh, make_object_set, write_stl
    from nbv.objects.mesh import TriangleMesh

    cube = boxes_to_mesh([[0, 0, 0, 10, 10, 10]])
    write_stl(tmp_path / "closed.stl", cube)
    open_box = TriangleMesh(cube.vertices, cube.faces[:-2])  # one face missing
    write_stl(tmp_path / "open.stl", open_box)
    with pytest.raises(DataError, match=r"open.stl' is not a closed surface"):
        make_object_set(str(tmp_path))
    (tmp_path / "open.stl").unlink()
    assert make_object_set(str(tmp_path)).names == ("closed",)


def test_cuda_without_a_gpu_is_refused_before_writing(tmp_path: Path):
    import torch

    from nbv.errors import ConfigError
    from nbv.run import open_run

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="'cuda' on this machine"):
        open_run(tmp_path / "r", "tiny", ["classifier.device=cuda"])
    assert not (tmp_path / "r").exists()


def test_damaged_evaluation_inputs_are_one_line(tiny_run: Path, tmp_path: Path, capsys):
    run = _agent_run(tiny_run, tmp_path)
    starts = run / "eval" / "starts_objects.npz"
    starts.parent.mkdir(parents=True)
    starts.write_bytes(b"garbage")
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "starts_objects.npz" in err and "delete the file" in err
    starts.unlink()  # the advice; then a truncated agent checkpoint
    best = run / "agents" / "agent4" / "best_model.zip"
    best.write_bytes(best.read_bytes()[:200])
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "best_model.zip" in err and "cannot be loaded" in err and err.count("\n") == 1


def test_the_same_step_is_committed_once(tmp_path: Path):
    """The last checkpoint is written twice (at its step, and after the final validation): the
    second time only checkpoint.json changes, so a kill between files cannot break it."""
    from types import SimpleNamespace

    from nbv.agent.checkpoint import write_checkpoint

    buffer = SimpleNamespace(
        buffer_size=4,
        full=False,
        pos=1,
        **{k: np.zeros((4, 1, 2)) for k in ("observations", "next_observations", "actions")},
        rewards=np.zeros((4, 1)),
        dones=np.zeros((4, 1)),
        timeouts=np.zeros((4, 1)),
    )
    saves = []
    model = SimpleNamespace(
        num_timesteps=60,
        replay_buffer=buffer,
        save=lambda p: (saves.append(p), Path(p).write_bytes(os.urandom(16))),
        action_space=gym.spaces.Box(-1, 1, (2,)),
        get_env=lambda: SimpleNamespace(env_method=lambda name: [{"episode": 0}]),
    )
    write_checkpoint(tmp_path, model, [{"step": 30}], 1.0, True)
    zip_bytes = (tmp_path / "checkpoints" / "step_000000060" / "model.zip").read_bytes()
    write_checkpoint(tmp_path, model, [{"step": 30}, {"step": 60}], 2.0, False)
    assert len(saves) == 1
    assert (tmp_path / "checkpoints" / "step_000000060" / "model.zip").read_bytes() == zip_bytes
    state = json.loads((tmp_path / "checkpoint.json").read_text())
    assert state["validation"] == [{"step": 30}, {"step": 60}] and state["seconds"] == 2.0
    model.num_timesteps = 90
    write_checkpoint(tmp_path, model, [], 3.0, True)
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["step_000000090"]


def test_a_classifier_checkpoint_with_changed_bytes_is_refused(
    tiny_run: Path, tmp_path: Path, capsys
):
    """64 random bytes inside best.pt: torch still loads it (weights up to 1e31), so it is
    checked against the SHA-256 written beside it (best.pt.sha256) before it is used, by every
    reader (the env, `nbv classifier evaluate`); the advice, followed, restores it."""
    import hashlib

    import torch

    from nbv.classifier import Predictor
    from nbv.classifier.checkpoint import hash_record

    run = _copy_run(tiny_run, tmp_path)
    best = run / "classifiers" / "objects" / "best.pt"
    good = best.read_bytes()
    record = hash_record(best).read_text()
    assert record == f"{hashlib.sha256(good).hexdigest()}  best.pt\n"  # sha256sum's format
    damaged = bytearray(good)
    at = len(good) // 2
    damaged[at : at + 64] = np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8).tobytes()
    best.write_bytes(bytes(damaged))
    torch.load(best, weights_only=True)  # what made it dangerous: it loads
    with pytest.raises(DataError, match=r"best\.pt.*does not match the SHA-256.*damaged"):
        Predictor.from_checkpoint(best)
    assert main(["classifier", "evaluate", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "does not match the SHA-256" in err and len(err.strip().splitlines()) == 1
    best.unlink()  # the advice: delete it and rerun `nbv classifier train`
    assert main(["classifier", "train", "--model", "objects", "--run", str(run)]) == 0
    assert best.read_bytes() == good and hash_record(best).read_text() == record
    # a checkpoint written before the records existed is read as before
    hash_record(best).unlink()
    Predictor.from_checkpoint(best)


def test_a_full_disk_is_one_line_naming_the_path_and_nothing_is_torn(
    tmp_path: Path, monkeypatch, capsys
):
    import errno

    import nbv.io
    from nbv.io import atomic_save_with, atomic_write_text

    target = tmp_path / "a" / "file.txt"
    atomic_write_text(target, "before")

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(nbv.io.os, "fsync", full)
    with pytest.raises(OSError) as err:
        atomic_write_text(target, "after")
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert target.read_text() == "before" and sorted(p.name for p in target.parent.iterdir()) == [
        "file.txt"
    ]
    monkeypatch.undo()

    # torch reports a full disk as its own RuntimeError: with no space left it is one too
    class NoSpace:
        f_bavail, f_frsize = 0, 4096

    monkeypatch.setattr(nbv.io.os, "statvfs", lambda p: NoSpace())

    def torch_like(p: Path) -> None:
        p.write_bytes(b"partial")
        raise RuntimeError(
            "[enforce fail at inline_container.cc:672] . PytorchStreamWriter failed writing "
            "file data/0: file write failed"
        )

    with pytest.raises(OSError) as err:
        atomic_save_with(tmp_path / "a" / "model.zip", torch_like)
    assert err.value.errno == errno.ENOSPC and err.value.filename.endswith("model.zip")
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.txt"]
    monkeypatch.undo()
    with pytest.raises(RuntimeError, match="file write failed"):  # space left: not a full disk
        atomic_save_with(tmp_path / "a" / "model.zip", torch_like)

    # through the CLI, the disk full after the run's config.yaml was written: one line with
    # the path and what to do, no traceback, exit 2
    calls = []
    real_fsync = os.fsync

    def full_after_the_first(fd: int) -> None:
        calls.append(fd)
        if len(calls) > 1:
            full(fd)
        real_fsync(fd)

    monkeypatch.setattr(nbv.io.os, "fsync", full_after_the_first)
    run = tmp_path / "run"
    assert main(["dataset", "generate", "--config", "tiny", "--run", str(run)]) == 2
    err_text = capsys.readouterr().err.strip()
    assert len(err_text.splitlines()) == 1 and "Traceback" not in err_text
    assert "No space left on device" in err_text and "run the same command again" in err_text
    assert str(run) in err_text
    # a read-only folder, likewise
    monkeypatch.undo()

    def read_only(fd: int) -> None:
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(nbv.io.os, "fsync", read_only)
    with pytest.raises(OSError, match="Read-only") as err:
        atomic_write_text(target, "after")
    assert err.value.filename == str(target)


def test_identical_agent_trainings_give_identical_zips(tiny_run: Path, tmp_path: Path):
    """SB3's zips held memory addresses and the time: agent_sha256 in metrics.json differed
    between identical runs. Now the same bytes, and they still load (safely) and resume."""
    import zipfile

    from stable_baselines3 import SAC

    from nbv.agent.safe_zip import safe_custom_objects

    a = _agent_run(tiny_run, tmp_path)
    files = ("agents/agent4/best_model.zip", "agents/agent4/checkpoints/step_000000060/model.zip")
    first = {rel: (a / rel).read_bytes() for rel in files}
    shutil.rmtree(a / "agents" / "agent4")
    time.sleep(1.1)  # another second: the zip's clock would differ
    assert main(["agent", "train", "--agent", "agent4", "--run", str(a)]) == 0
    for rel in files:
        assert (a / rel).read_bytes() == first[rel], rel
        assert b" at 0x" not in zipfile.ZipFile(a / rel).read("data")
    best = a / "agents/agent4/best_model.zip"
    model = SAC.load(best, custom_objects=safe_custom_objects(best))
    assert model.num_timesteps > 0


def test_a_damaged_meta_file_is_regenerated(tiny_run: Path, tmp_path: Path):
    """Random bytes inside a chunk's meta file (not in the member that was read): `dataset
    generate` said done and export-png failed with zipfile.BadZipFile. Now every member is
    checked and the chunk is made again, identically."""
    import zipfile

    from nbv.data.generate import chunk_problem
    from nbv.run import RunLayout

    run = tmp_path / "run"
    shutil.copytree(tiny_run / "images", run / "images")
    shutil.copy(tiny_run / "config.yaml", run / "config.yaml")
    layout = RunLayout(run).image_files
    meta = layout.meta(1)
    good = meta.read_bytes()
    with zipfile.ZipFile(meta) as z:
        info = z.getinfo("pose_id.npy")
    at = info.header_offset + 30 + len(info.filename) + 80  # inside pose_id's data
    damaged = bytearray(good)
    damaged[at : at + 16] = bytes(range(16))
    meta.write_bytes(bytes(damaged))
    assert chunk_problem(layout, 1) == f"{meta} is damaged"
    assert main(["dataset", "generate", "--run", str(run)]) == 0
    assert meta.read_bytes() == good
    assert main(["dataset", "export-png", "--run", str(run), "--out", str(tmp_path / "png")]) == 0


def test_damaged_evaluation_files_are_rebuilt_by_rerunning(tiny_run: Path, tmp_path: Path, capsys):
    """steps.csv cut short or metrics.json damaged after an evaluation finished: the rerun said
    nothing and reused them. Now each is noticed (steps.csv's SHA-256 is in metrics.json) and
    that policy is evaluated again, to the same files."""
    run = _agent_run(tiny_run, tmp_path)
    files_dir = run / "eval" / "agent4"
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 0
    steps = files_dir / "random" / "steps.csv"
    metrics = files_dir / "sweep" / "metrics.json"
    good_steps, good_metrics = steps.read_bytes(), metrics.read_bytes()
    steps.write_bytes(good_steps[: len(good_steps) // 2])
    metrics.write_text("{")
    capsys.readouterr()
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 0
    out = capsys.readouterr().out
    assert "[eval agent4/random] its steps.csv is missing or damaged: evaluating again" in out
    assert "[eval agent4/sweep] its metrics.json is damaged: evaluating again" in out
    assert "[eval agent4/start_only]" not in out  # intact: reused
    assert steps.read_bytes() == good_steps and metrics.read_bytes() == good_metrics


def test_a_damaged_validation_csv_is_named_not_drawn(tiny_run: Path, tmp_path: Path, capsys):
    """validation.csv cut short after training: the report drew a shorter curve from it. Now
    training.json records its SHA-256 and the report names the file and what to do."""
    run = _agent_run(tiny_run, tmp_path)
    validation = run / "agents" / "agent4" / "validation.csv"
    good = validation.read_bytes()
    validation.write_bytes(good[: len(good) // 2])
    assert main(["report", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "validation.csv" in err and "does not match the SHA-256 in training.json" in err
    assert "nbv agent train --agent agent4" in err and len(err.strip().splitlines()) == 1
    validation.write_bytes(good)  # restored: drawn again
    assert main(["report", "--run", str(run)]) == 0
    assert (run / "agents" / "validation.png").exists()


@pytest.mark.parametrize("killed_at", [1, 2, 3])
def test_a_kill_between_a_checkpoint_and_its_record_leaves_one_that_loads(
    tmp_path: Path, monkeypatch, killed_at: int
):
    """save() writes the record (new and old hash), the checkpoint, the record (new hash): a
    kill before any of the three leaves a checkpoint its record accepts (last.pt could not be
    restored from anything, so a refused one meant training again)."""
    import torch

    import nbv.classifier.checkpoint as ckpt

    path = tmp_path / "last.pt"
    ckpt.save(path, {"format": "x", "w": torch.zeros(2)})
    real = ckpt.atomic_open
    calls = []

    def killed(p):  # type: ignore[no-untyped-def]
        calls.append(p)
        if len(calls) == killed_at:
            raise KeyboardInterrupt
        return real(p)

    monkeypatch.setattr(ckpt, "atomic_open", killed)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(path, {"format": "x", "w": torch.ones(2)})
    monkeypatch.undo()
    ckpt._verify(path, path.read_bytes())  # the old or the new checkpoint, accepted either way
    w = torch.load(path, weights_only=True)["w"]
    assert torch.equal(w, torch.ones(2) if killed_at == 3 else torch.zeros(2))


def test_a_damaged_accuracy_json_is_named_and_rebuilt(tiny_run: Path, tmp_path: Path, capsys):
    """classifiers/accuracy.json damaged after the classifiers' evaluation: the report printed
    accuracy.md whatever accuracy.json held. Now the report reads the record, checked: a damaged
    one is one line naming it and the command that rebuilds it, which works when run; numbers
    of a checkpoint that changed since are marked."""
    run = _copy_run(tiny_run, tmp_path)
    accuracy = run / "classifiers" / "accuracy.json"
    accuracy.unlink(missing_ok=True)  # the tiny run's own evaluation, copied with the models
    assert main(["classifier", "evaluate", "--run", str(run)]) == 0
    good = json.loads(accuracy.read_text())
    # evaluated again with the same checkpoints (a resumed study): not redone, no time added
    stamp, timings = accuracy.stat().st_mtime_ns, (run / "timings.json").read_text()
    capsys.readouterr()
    assert main(["classifier", "evaluate", "--run", str(run)]) == 0
    assert "already evaluated" in capsys.readouterr().out
    assert accuracy.stat().st_mtime_ns == stamp and (run / "timings.json").read_text() == timings
    trained = {p.parent.name for p in (run / "classifiers").glob("*/best.pt")}
    assert set(good["checkpoint_sha256"]) == trained and "objects" in trained
    for damage in (
        b"\x8f\x00 random bytes",
        b'{"preset": "tiny"}',
        json.dumps({**good, "models": {"objects": {"objects": {"accuracy": "high"}}}}).encode(),
    ):
        accuracy.write_bytes(damage)
        capsys.readouterr()
        assert main(["report", "--run", str(run)]) == 2
        err = capsys.readouterr().err
        assert "accuracy.json" in err and len(err.strip().splitlines()) == 1
        assert f"nbv classifier evaluate --run {run}" in err
    assert main(["classifier", "evaluate", "--run", str(run)]) == 0  # the advice, followed
    assert main(["report", "--run", str(run)]) == 0
    report = (run / "report.md").read_text()
    assert "M(S_objects) |" in report and "older checkpoint" not in report
    accuracy.write_text(json.dumps({**good, "checkpoint_sha256": {"objects": "0" * 64}}))
    assert main(["report", "--run", str(run)]) == 0
    assert "older checkpoint of M(S_objects)" in (run / "report.md").read_text()


_STAGES_SCRIPT = """
import sys, time
from pathlib import Path

def work(cfg, run, task):
    from tqdm import tqdm
    bar = tqdm(total=10, desc=task.arg)  # a stage's progress bar, as every long stage has
    (Path(run) / f"started-{task.arg}").write_text("")
    time.sleep(120)

if __name__ == "__main__":
    from nbv.config import load_config
    from nbv.study import Task, run_tasks
    try:
        run_tasks(load_config("tiny"), Path(sys.argv[1]), [Task("agent", "a"), Task("agent", "b")], 2, work)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
"""


def test_ctrl_c_under_two_jobs_leaves_no_leaked_semaphores(tmp_path: Path):
    """Ctrl-C (SIGINT to the process group) while two stage workers show progress bars: the
    workers were stopped holding tqdm's multiprocessing lock and Python's resource_tracker
    warned "There appear to be 2 leaked semaphore objects" after "interrupted"."""
    script = tmp_path / "stages.py"
    script.write_text(_STAGES_SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group, as a terminal's foreground job
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    t0 = time.monotonic()
    while len(list(tmp_path.glob("started-*"))) < 2 and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in err
    assert "leaked" not in err and "resource_tracker" not in err, err
