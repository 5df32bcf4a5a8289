"""``nbv sweep`` on Ray: the study's stages as Ray tasks, for several seeds at once.

Each seed is a normal run folder (``DIR/seed-K``, the same as ``nbv reproduce --set seed=K``),
and each of its stages (:func:`nbv.study.study_tasks`, after the image sets) is one Ray task
that asks for the CPUs and GPUs it uses (:func:`stage_resources`) and starts when the tasks it
reads from are done: image sets -> classifiers (M_pre after M(S_objects)) -> classifier
evaluation and agents (agent5 after agent4) -> each agent's evaluation -> the seed's report.
Ray runs whatever is ready in parallel, across seeds and within one.

Faults: a task whose worker process dies or whose node is lost is run again by Ray (up to
:data:`RETRIES` times), and the stage resumes from its own checkpoints, so the numbers are those
of an uninterrupted run (tested by killing a worker mid-way). A stage's own error (bad data, a
full disk) is not retried: it stops the sweep with its one-line message. Run folders must be on
storage every node sees; a task on a node that does not see its folder fails with a clear error.

Ray is an optional extra (``pip install -e ".[ray]"``); nothing here imports it at module level.
"""

from __future__ import annotations

import logging
import re
import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError, NbvError, first_line
from nbv.run import RunLayout, RunLock, open_run
from nbv.stages import log
from nbv.stages.reuse import reuse_parts
from nbv.study import Task, ready_tasks, reused_seeds, run_task, seed_run, study_tasks

#: how often Ray runs a task again after its worker process died or its node was lost
RETRIES = 3
#: the GPU share an agent training or an evaluation asks for when the classifier runs on a
#: GPU (its forward passes are small: four such stages share one GPU)
GPU_SHARE_SMALL = 0.25


def wants_gpu(device: str, cluster_has_gpu: bool) -> bool:
    """Whether a stage on ``device`` (auto | cpu | cuda | cuda:N) should ask Ray for a GPU."""
    return device.startswith("cuda") or (device == "auto" and cluster_has_gpu)


def stage_resources(cfg: ExperimentConfig, kind: str, cluster_has_gpu: bool) -> dict[str, float]:
    """What one stage asks Ray for: ``num_cpus`` (the processes or torch threads it runs) and
    ``num_gpus``. Image sets: ``dataset.workers`` rendering processes. Classifier training and
    evaluation: ``classifier.threads`` (0, all cores, asks for 1) and one GPU when the classifier
    runs on one. An agent: one core per environment (``agent.n_envs``), one more with
    ``agent.overlap`` (its updates run beside the environments), and a quarter GPU for its
    classifier's forward passes. An evaluation and a report: one core (and the quarter GPU for
    the evaluation)."""
    gpu = wants_gpu(cfg.classifier.device, cluster_has_gpu)
    if kind == "images":
        return {"num_cpus": float(cfg.dataset.workers), "num_gpus": 0.0}
    if kind in ("classifier", "classifier_evaluation"):
        return {"num_cpus": float(cfg.classifier.threads or 1), "num_gpus": 1.0 if gpu else 0.0}
    if kind == "agent":
        cpus = cfg.agent.n_envs + (1 if cfg.agent.overlap else 0)
        return {"num_cpus": float(cpus), "num_gpus": GPU_SHARE_SMALL if gpu else 0.0}
    if kind in ("evaluation", "baselines"):
        return {"num_cpus": 1.0, "num_gpus": GPU_SHARE_SMALL if gpu else 0.0}
    if kind == "report":
        return {"num_cpus": 1.0, "num_gpus": 0.0}
    raise ValueError(f"unknown stage kind {kind!r}")


#: the config key that sets each stage's CPU request, for the error when no node has that many
CPU_KEYS = {
    "images": "dataset.workers",
    "classifier": "classifier.threads",
    "classifier_evaluation": "classifier.threads",
    "agent": "agent.n_envs",
}


def check_fits(cfg: ExperimentConfig, nodes: list[dict[str, float]], has_gpu: bool) -> None:
    """Every stage fits on at least one node (``nodes``: each alive node's resources, as
    ``ray.nodes()`` gives them); otherwise Ray would wait for ever. The error names the key."""
    if wants_gpu(cfg.classifier.device, has_gpu) and not any(n.get("GPU", 0) for n in nodes):
        raise ConfigError(
            f"classifier.device: invalid value {cfg.classifier.device!r} on this cluster "
            "(allowed: auto | cpu; no node has a GPU)"
        )
    for kind, key in CPU_KEYS.items():
        need = stage_resources(cfg, kind, has_gpu)
        if not any(
            n.get("CPU", 0) >= need["num_cpus"] and n.get("GPU", 0) >= need["num_gpus"]
            for n in nodes
        ):
            most = max((n.get("CPU", 0) for n in nodes), default=0)
            if kind == "agent" and cfg.agent.overlap:
                key = "agent.n_envs (+1 with agent.overlap)"
            raise ConfigError(
                f"{key}: invalid value {need['num_cpus']:g} on this cluster (allowed: at most "
                f"{most:g}, the CPUs of its largest node (with a GPU where the stage needs one); "
                f"a {kind} stage asks for one CPU per "
                f"{'thread' if 'threads' in key else 'process'})"
            )


def run_stage(cfg: ExperimentConfig, run: str, task: Task, *after: Any) -> dict[str, Any]:
    """One stage in a Ray worker (``after``: the results of the stages it waits for, which Ray
    hands over once they are done). Returns where and how long it ran."""
    import os

    import ray

    folder = Path(run)
    if not RunLayout(folder).config.exists():
        raise DataError(
            f"run folder {run!r} is not visible on node {socket.gethostname()} "
            f"({ray.util.get_node_ip_address()}): run folders must be on storage every node "
            "sees, e.g. an NFS mount at the same path (docs/SCALE.md)"
        )
    t0 = time.perf_counter()
    run_task(cfg, folder, task)
    return {
        "seed": cfg.seed,
        "stage": task.name,
        "node_id": ray.get_runtime_context().get_node_id(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "seconds": round(time.perf_counter() - t0, 3),
    }


def ray_sweep(
    config: str,
    overrides: Sequence[str],
    runs: Path,
    seeds: Sequence[int],
    address: str | None = None,
    reuse: Path | None = None,
) -> tuple[Path, Path]:
    """Every seed's study as Ray tasks on a local Ray sized to this machine (``address`` None)
    or on the cluster at ``address`` (``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``), then the
    across-seed report in ``runs``. Writes ``runs/sweep_tasks.json``: each stage's seed, node,
    host and time. Resumable as every stage is: the same call after a crash finishes the
    sweep. ``reuse``: as :func:`nbv.study.sweep`'s, taken here before any stage is sent."""
    try:
        import ray
    except ImportError:
        raise ConfigError(
            'nbv sweep: Ray is not installed (pip install -e ".[ray]"); or run the seeds one '
            "after another here with --local-sequential"
        ) from None
    from nbv.evaluate.report import write_sweep_report
    from nbv.io import atomic_write_json

    if address not in (None, "auto"):
        check_address(address)
    sources = reused_seeds(config, overrides, runs, seeds, reuse)  # checked before any work
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(
                address=address,
                include_dashboard=False,
                logging_level=logging.WARNING,
                log_to_driver=True,
            )
        except ConnectionError as exc:  # --address auto without a cluster on this machine
            raise ConfigError(
                f"--address: no Ray cluster at {address!r} ({first_line(exc)}); start one "
                "with `ray start --head` (docs/SCALE.md), or leave --address out for a local Ray"
            ) from None
    folders, cfgs, locks = [], [], []
    try:
        for seed in seeds:  # each folder's config is written (and checked) here, before any work
            run, cfg = open_run(seed_run(runs, seed), config, [*overrides, f"seed={seed}"])
            locks.append(RunLock(run))
            folders.append(run.resolve())
            cfgs.append(cfg)
            source = sources[seed]
            if source is not None:
                reuse_parts(cfg, run, source)
        records = _run_graph(ray, cfgs, folders)
    finally:
        for lock in locks:
            lock.release()
        if started_here:
            ray.shutdown()
    atomic_write_json(runs / "sweep_tasks.json", {"tasks": records})
    nodes = {r["node_id"] for r in records}
    log(f"[sweep] {len(records)} stages on {len(nodes)} node(s)")
    return write_sweep_report(runs, folders)


def submission_order(tasks: list[Task]) -> list[Task]:
    """``tasks`` with each one after the tasks it reads from (among those listed), in list
    order otherwise: Ray is handed a task's dependencies as results, so they must exist first."""
    known = {t.name for t in tasks}
    waiting, order, placed = list(tasks), [], set[str]()
    while waiting:
        ready = ready_tasks(waiting, placed, known)
        if not ready:
            raise ValueError(f"tasks wait for each other: {[t.name for t in waiting]}")
        for task in ready:
            order.append(task)
            placed.add(task.name)
            waiting.remove(task)
    return order


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """``HOST:PORT`` or ``ray://HOST:PORT``, and something answers there: otherwise a one-line
    error now (Ray itself would retry for minutes)."""
    match = re.fullmatch(r"(?:ray://)?([A-Za-z0-9_.\-]+):(\d{1,5})", address)
    if match is None:
        raise ConfigError(
            f"--address: invalid value {address!r} (allowed: auto | HOST:PORT | ray://HOST:PORT)"
        )
    try:
        socket.create_connection((match[1], int(match[2])), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(
            f"--address: cannot reach a Ray cluster at {address!r} ({exc}); start one with "
            "`ray start --head` (docs/SCALE.md), or leave --address out for a local Ray"
        ) from None


def _run_graph(ray: Any, cfgs: list[ExperimentConfig], folders: list[Path]) -> list[dict]:
    """Submit every seed's stages with their dependencies; wait for all of them. The first
    stage error cancels the rest and is raised as its own (one-line) error."""
    has_gpu = ray.cluster_resources().get("GPU", 0) > 0
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    for cfg in cfgs:
        check_fits(cfg, nodes, has_gpu)
    remote = ray.remote(max_retries=RETRIES)(run_stage)
    refs: list[Any] = []
    for cfg, run in zip(cfgs, folders, strict=True):

        def submit(
            task: Task, after: list[Any], cfg: ExperimentConfig = cfg, run: Path = run
        ) -> Any:
            return remote.options(
                name=f"seed-{cfg.seed} {task.name}", **stage_resources(cfg, task.kind, has_gpu)
            ).remote(cfg, str(run), task, *after)

        images = submit(Task("images"), [])
        by_name: dict[str, Any] = {}
        for task in submission_order(study_tasks(cfg)):
            after = [by_name[n] for n in task.needs if n in by_name]
            by_name[task.name] = submit(task, [images, *after])
        report = submit(Task("report"), list(by_name.values()))
        refs += [images, *by_name.values(), report]
        log(f"[sweep] seed {cfg.seed}: {len(by_name) + 2} stages submitted -> {run}")
    records: list[dict] = []
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            records.append(ray.get(done[0]))
            r = records[-1]
            log(f"[sweep] seed {r['seed']}: {r['stage']} done on {r['host']} in {r['seconds']} s")
    except ray.exceptions.RayTaskError as exc:
        for ref in pending:
            ray.cancel(ref, force=True)
        cause = getattr(exc, "cause", None)
        if isinstance(cause, NbvError):
            raise type(cause)(str(cause)) from None
        raise
    return records
