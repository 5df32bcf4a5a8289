"""The study: its stages (:mod:`nbv.stages`) in order, as resumable tasks run one or several at
a time (``nbv reproduce``), and for several seeds (``nbv sweep``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError
from nbv.paper import MODEL_LABELS
from nbv.run import RunLayout, read_times
from nbv.stages import StageClock, log
from nbv.stages.agents import agent_config, train_agent
from nbv.stages.classifiers import MODEL_TRAIN_SET, evaluate_classifiers, train_model
from nbv.stages.evaluation import (
    baselines_key,
    evaluate_agent,
    evaluate_baselines,
    evaluation_config,
)
from nbv.stages.images import generate_dataset


@dataclass(frozen=True)
class Task:
    """One resumable stage of ``nbv reproduce``: ``kind`` is the stage, ``arg`` its model or
    agent folder, ``needs`` the names of the tasks it reads from. :func:`study_tasks` lists those
    between the image sets and the report (the two stages every other one waits for)."""

    kind: Literal[
        "images",
        "classifier",
        "classifier_evaluation",
        "agent",
        "baselines",
        "evaluation",
        "report",
    ]
    arg: str = ""
    needs: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return f"{self.kind} {self.arg}".strip()


def study_tasks(cfg: ExperimentConfig) -> list[Task]:
    """The study after the image sets, in the order one job runs it: the three classifiers, the
    baselines, the classifiers' evaluation, the agents, then each agent's evaluation. ``needs``
    is what each stage reads: a classifier (M_pre starts from M(S_objects)), an agent (agent5
    starts from agent4), so stages without a path between them may run at once. The baselines
    of the agents that share them (:func:`nbv.stages.evaluation.baselines_key`: the agents of a
    scene mode) are one task, which needs only their classifier, so it runs beside the agents'
    training; each of those agents' evaluation then runs the agent alone.

    With several jobs the order is the priority among ready tasks: the baselines before the
    agents and the classifiers' evaluation (which nothing but the report reads) before the agents
    kept the two cores busiest in a replay of the quick and standard studies' stage times
    (docs/PERFORMANCE.md)."""
    classifiers = [
        Task("classifier", m, ("classifier objects",) if m == "robot_pre" else ())
        for m in MODEL_TRAIN_SET
    ]
    evaluation = Task("classifier_evaluation", "", tuple(t.name for t in classifiers))
    names = {agent: agent_config(cfg, agent) for agent in cfg.reproduce.agents}
    trained = {name for name, _ in names.values()}
    agents, baselines, evaluations = [], [], []
    shared: dict[str, str] = {}  # baselines key -> the agent whose evaluation runs them
    for name, acfg in names.values():
        needs = [f"classifier {acfg.env.classifier}"]
        if acfg.agent.init_from in trained:
            needs.append(f"agent {acfg.agent.init_from}")
        agents.append(Task("agent", name, tuple(needs)))
        needs = [f"agent {name}"]
        if any(p != "agent" for p in acfg.eval.policies):
            key = baselines_key(evaluation_config(cfg, name)[1])
            if key not in shared:
                shared[key] = name
                baselines.append(Task("baselines", name, (f"classifier {acfg.env.classifier}",)))
            needs.append(f"baselines {shared[key]}")
        evaluations.append(Task("evaluation", name, tuple(needs)))
    return classifiers + baselines + [evaluation] + agents + evaluations


def ready_tasks(tasks: list[Task], done: set[str], known: set[str]) -> list[Task]:
    """Those of ``tasks`` whose needs are all ``done`` (a need outside ``known``, the tasks
    being run, is taken as done already)."""
    return [t for t in tasks if all(n in done or n not in known for n in t.needs)]


def run_task(cfg: ExperimentConfig, run: Path, task: Task) -> None:
    """Run one stage (in this process, in a ``--jobs`` worker or in a Ray task)."""
    if task.kind == "images":
        generate_dataset(cfg, run)
    elif task.kind == "report":
        from nbv.evaluate.report import write_report

        write_report(run)
    elif task.kind == "classifier":
        log(f"[reproduce] classifier {MODEL_LABELS[task.arg]}")
        train_model(cfg, run, task.arg)
    elif task.kind == "classifier_evaluation":
        log("[reproduce] classifier evaluation")
        evaluate_classifiers(cfg, run)
    elif task.kind == "agent":  # arg: the agent's folder name, which agent_config maps to itself
        log(f"[reproduce] agent {task.arg}")
        train_agent(cfg, run, task.arg)
    elif task.kind == "baselines":
        log(f"[reproduce] the baselines of {task.arg}'s evaluation")
        evaluate_baselines(cfg, run, task.arg)
    else:
        log(f"[reproduce] evaluation of {task.arg}")
        evaluate_agent(cfg, run, task.arg)


def default_jobs(cfg: ExperimentConfig) -> int:
    """One job per usable CPU core for the classifiers' torch threads (the agents and the
    evaluation use one core each)."""
    import os

    if hasattr(os, "sched_getaffinity"):
        cores = len(os.sched_getaffinity(0))
    else:
        cores = os.cpu_count() or 1
    return max(1, cores // (cfg.classifier.threads or cores))


def run_tasks(
    cfg: ExperimentConfig,
    run: Path,
    tasks: list[Task],
    jobs: int,
    work: Callable[[ExperimentConfig, Path, Task], None] = run_task,
) -> None:
    """Run ``tasks`` with up to ``jobs`` at once, each as soon as what it needs is done, in list
    order among those ready. One job runs them in list order in this process. Every stage is
    seeded from the config alone, so the results do not depend on ``jobs`` (tested). An error,
    Ctrl-C or SIGTERM stops the other workers at once; every stage resumes on the next call.
    ``work`` runs one task (a module-level function, so that workers can import it)."""
    if jobs <= 1:
        for task in tasks:
            work(cfg, run, task)
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    known = {t.name for t in tasks}
    pending = list(tasks)
    done: set[str] = set()
    running: dict[Future[None], Task] = {}
    # spawn, not fork: the parent has torch's thread pools; the workers are not daemons, so an
    # agent with agent.n_envs > 1 can start its own environment processes
    pool = ProcessPoolExecutor(
        jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init
    )
    try:
        while pending or running:
            for task in ready_tasks(pending, done, known):
                if len(running) >= jobs:
                    break
                pending.remove(task)
                running[pool.submit(work, cfg, run, task)] = task
            if not running:
                raise ValueError(f"tasks wait for each other: {[t.name for t in pending]}")
            finished, _ = wait(running, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                future.result()  # a stage's error is raised here, with its own message
                done.add(task.name)
    except BaseException:
        _stop_workers(pool)
        raise
    pool.shutdown()


def _worker_init() -> None:
    """A worker's progress bars share a thread lock, not tqdm's default multiprocessing one: a
    worker stopped by :func:`_stop_workers` cannot release a semaphore, and each left
    ``resource_tracker: There appear to be N leaked semaphore objects`` after "interrupted"."""
    import threading

    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())


def _stop_workers(pool: Any) -> None:
    """Kill a process pool's workers now (Python 3.14 has ``terminate_workers``; before it, the
    executor's process table is the only handle on them)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown clears it
    for process in processes:
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.join(5)


def reproduce(
    cfg: ExperimentConfig, run: Path, jobs: int = 1, reuse: Path | None = None
) -> tuple[Path, Path]:
    """The whole study in one resumable run folder: image sets -> the three classifiers ->
    the baselines and the classifiers' evaluation -> the agents -> their evaluation -> report
    (:func:`study_tasks`). Each stage resumes
    where it stopped, so the same command after a crash finishes the study. With ``jobs`` > 1
    the stages that do not depend on each other run at once (:func:`run_tasks`). ``reuse``:
    a run folder whose image sets and classifiers, made with the same settings, are taken
    first (:mod:`nbv.stages.reuse`)."""
    before = read_times(RunLayout(run).timings)
    with StageClock(run, f"reproduce_jobs{jobs}", RunLayout(run).wall_time) as clock:
        if reuse is not None:
            from nbv.stages.reuse import reuse_parts

            reuse_parts(cfg, run, reuse)
        log(f"[reproduce] preset {cfg.name}: image sets")
        generate_dataset(cfg, run)
        run_tasks(cfg, run, study_tasks(cfg), jobs)
        seconds = clock.seconds
        # each stage adds its seconds only when it did work: a call that found the study done
        # (e.g. a later `nbv sweep` passing a finished seed) leaves the study's time as it was
        worked = read_times(RunLayout(run).timings) != before
        if worked:
            clock.worked()
    from nbv.evaluate.report import write_report

    paths = write_report(run)
    done = "" if worked else "; every stage was done already, the study's time is unchanged"
    log(f"[reproduce] done in {seconds:.0f} s (this call, jobs {jobs}){done}")
    return paths


def seed_run(runs: Path, seed: int) -> Path:
    """The run folder of ``seed`` in a sweep's folder."""
    return runs / f"seed-{seed}"


def reused_seeds(
    config: str,
    overrides: Sequence[str],
    runs: Path,
    seeds: Sequence[int],
    reuse: Path | None,
) -> dict[int, Path | None]:
    """Each seed's run folder in the sweep folder ``reuse`` (``nbv sweep --reuse``; None: a
    seed it lacks is made from the start, and a seed whose folder in ``runs`` has every part
    already needs none), each checked before any work
    (:func:`nbv.stages.reuse.check_reusable`)."""
    from nbv.config import load_config
    from nbv.stages.reuse import check_reusable, has_every_part

    if reuse is None:
        return dict.fromkeys(seeds)
    reuse = Path(reuse)
    wanted = [seed for seed in seeds if not has_every_part(seed_run(runs, seed))]
    sources: dict[int, Path | None] = dict.fromkeys(seeds)
    if not wanted:
        return sources  # a resumed sweep that took every part already
    if reuse.exists() and reuse.resolve() == Path(runs).resolve():
        raise ConfigError(f"--reuse {str(reuse)!r}: is this sweep's own --runs folder")
    if RunLayout(reuse).config.exists():
        raise ConfigError(
            f"--reuse {str(reuse)!r}: a run folder, not a sweep's folder of seed-K run folders "
            "(for one run: nbv reproduce --reuse)"
        )
    found = [seed for seed in wanted if seed_run(reuse, seed).is_dir()]
    if not found:
        raise ConfigError(
            f"--reuse {str(reuse)!r}: holds none of the seeds' folders "
            f"({', '.join(seed_run(reuse, s).name for s in wanted)}); allowed: a sweep's "
            "--runs folder"
        )
    for seed in wanted:
        if seed in found:
            check_reusable(load_config(config, [*overrides, f"seed={seed}"]), seed_run(reuse, seed))
            sources[seed] = seed_run(reuse, seed)
        else:
            log(f"[sweep] seed {seed}: {seed_run(reuse, seed)} does not exist; nothing to reuse")
    return sources


def sweep(
    config: str,
    overrides: Sequence[str],
    runs: Path,
    seeds: Sequence[int],
    jobs: int = 1,
    reuse: Path | None = None,
) -> tuple[Path, Path]:
    """The study (:func:`reproduce`) for each seed, one after another, each in its own run
    folder ``runs/seed-K`` (a normal run: every command understands it, and it resumes), then
    the across-seed report in ``runs/``. A seed's run is exactly ``nbv reproduce --config CONFIG
    --set ... --set seed=K`` (with ``reuse``, ``--reuse REUSE/seed-K`` where that folder
    exists: :func:`reused_seeds`)."""
    from nbv.evaluate.report import write_sweep_report
    from nbv.run import RunLock, open_run

    sources = reused_seeds(config, overrides, runs, seeds, reuse)
    folders = []
    for k, seed in enumerate(seeds):
        # a folder made before must hold the same study (open_run refuses another config)
        run, cfg = open_run(seed_run(runs, seed), config, [*overrides, f"seed={seed}"])
        log(f"[sweep] seed {seed} ({k + 1} of {len(seeds)}) -> {run}")
        lock = RunLock(run)
        try:
            reproduce(cfg, run, jobs, sources[seed])
        finally:
            lock.release()
        folders.append(run)
    return write_sweep_report(runs, folders)
