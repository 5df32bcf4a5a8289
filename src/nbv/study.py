"""The stages of a study, each a function of (config, run folder) that resumes where it stopped.

The CLI calls exactly one of these per command; ``reproduce`` calls them in order.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from nbv import paper
from nbv.config import OBSERVATIONS, ExperimentConfig, agent_folder_name, with_overrides
from nbv.errors import ConfigError, DataError
from nbv.io import atomic_write_csv, atomic_write_json, atomic_write_text, file_sha256
from nbv.paper import MODEL_LABELS
from nbv.results import (
    RENAMED,
    ClassifierAccuracy,
    EvalSummary,
    ImageSetManifest,
    TrainingSummary,
    load_policy_metrics,
)
from nbv.run import RunLayout

MODEL_TRAIN_SET = {"objects": "objects", "robot": "robot", "robot_pre": "robot"}

#: The evaluation protocol (stored with every policy's metrics and the summary; metrics of
#: another are redone): 2 = issue 28's (IK-checked label-free baselines, look-ahead that never
#: commands a refused candidate, new views by env.new_view_min_*).
PROTOCOL = 2


def log(msg: str) -> None:
    print(msg, flush=True)


def record_time(run: Path, stage: str, seconds: float, path: Path | None = None) -> None:
    """Add this call's wall time to ``timings.json`` (or ``path``), summed over resumed calls.
    Stages that run at once (``nbv reproduce --jobs``) update it under a lock."""
    from nbv.io import exclusive, read_json

    layout = RunLayout(run)
    path = path or layout.timings
    with exclusive(layout.timings_lock):
        data: dict[str, Any] = read_json(path, "stage timings") if path.exists() else {}
        data[stage] = round(float(data.get(stage, 0.0)) + seconds, 2)
        atomic_write_json(path, data)


# ----------------------------------------------------------------------------- image sets
def generate_dataset(cfg: ExperimentConfig, run: Path) -> ImageSetManifest:
    from tqdm import tqdm

    from nbv.data.generate import generate_image_sets

    t0 = time.perf_counter()
    bar = tqdm(total=None, desc="image sets (chunks)", unit="chunk", disable=None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        manifest = generate_image_sets(cfg, run, progress)
    finally:
        bar.close()
    record_time(run, "dataset", time.perf_counter() - t0)
    return manifest


# ----------------------------------------------------------------------------- classifiers


def train_model(cfg: ExperimentConfig, run: Path, model: str) -> Any:
    """Train M(S_objects) (``objects``), M(S_robot) (``robot``) or M_pre(S_robot) (``robot_pre``)."""
    from nbv.classifier import train_classifier
    from nbv.data.generate import load_image_set

    if model not in MODEL_TRAIN_SET:
        raise ConfigError(
            f"--model: invalid value {model!r} (allowed: {', '.join(MODEL_TRAIN_SET)})"
        )
    data = load_image_set(run, MODEL_TRAIN_SET[model], cfg)
    init = None
    if model == "robot_pre":
        init = RunLayout(run).classifier("objects").best
        if not init.exists():
            raise DataError(
                f"M_pre(S_robot) is fine-tuned from M(S_objects), which is not trained in {str(run)!r}: "
                f"run `nbv classifier train --model objects --run {run}` first"
            )
    tr, va = data.indices("train"), data.indices("val")
    t0 = time.perf_counter()
    result = train_classifier(
        data.images.take(tr),
        data.labels[tr],
        data.images.take(va),
        data.labels[va],
        n_classes=len(data.class_names),
        cfg=cfg.classifier,
        out_dir=RunLayout(run).classifier(model).dir,
        seed=cfg.seed + list(MODEL_TRAIN_SET).index(model),
        init_checkpoint=init,
        log=lambda m: log(f"[{MODEL_LABELS[model]}] {m}"),
        class_names=data.class_names,
    )
    record_time(run, f"classifier_{model}", time.perf_counter() - t0)
    return result


def evaluate_classifiers(cfg: ExperimentConfig, run: Path) -> ClassifierAccuracy:
    """Every trained model on both test sets: the paper's table, per-class accuracy, confusion
    matrices (PNG + CSV) and UMAP embeddings of the softmax outputs."""
    from nbv.classifier import Predictor
    from nbv.classifier.metrics import accuracy, confusion_matrix, per_class_accuracy
    from nbv.data.generate import load_image_set
    from nbv.evaluate import plots

    t0 = time.perf_counter()
    sets = {s: load_image_set(run, s, cfg) for s in ("objects", "robot") if s in cfg.dataset.sets}
    layout = RunLayout(run)
    models: dict[str, dict[str, dict[str, Any]]] = {}
    hashes: dict[str, str] = {}
    for model in MODEL_TRAIN_SET:
        ckpt = layout.classifier(model).best
        if not ckpt.exists():
            continue
        hashes[model] = file_sha256(ckpt)
        predictor = Predictor.from_checkpoint(ckpt, device=cfg.classifier.device, inference="fp32")
        entry: dict[str, Any] = {}
        for set_name, data in sets.items():
            te = data.indices("test")
            probs = predictor.predict_proba(data.images.take(te)[:])
            y, pred = data.labels[te], probs.argmax(1)
            n = len(data.class_names)
            cm = confusion_matrix(y, pred, n)
            files = layout.classifier(model)
            np.savetxt(
                files.test_file(set_name, "confusion", "csv"),
                cm,
                delimiter=",",
                fmt="%.4f",
                header=",".join(data.class_names),
            )
            plots.confusion(
                cm,
                data.class_names,
                files.test_file(set_name, "confusion"),
                f"{MODEL_LABELS[model]} on the {set_name} test set ({cfg.name})",
            )
            plots.umap_embedding(
                probs,
                y,
                data.class_names,
                files.test_file(set_name, "umap"),
                f"UMAP of {MODEL_LABELS[model]} outputs, {set_name} test set",
                seed=cfg.seed,
            )
            entry[set_name] = {
                "accuracy": 100.0 * accuracy(y, pred),
                "per_class": dict(
                    zip(
                        data.class_names,
                        (100.0 * per_class_accuracy(y, pred, n)).tolist(),
                        strict=True,
                    )
                ),
                "n_test": int(len(y)),
                "paper": paper.ACCURACY[model][set_name],
            }
        models[model] = entry
    if not models:
        raise DataError(f"no trained classifier in {str(run)!r}: run `nbv classifier train` first")
    results = ClassifierAccuracy(
        preset=cfg.name,
        image_size_px=cfg.scene.camera.size_px,
        view=cfg.scene.camera.view,
        window_m=cfg.scene.camera.window_used_m,
        width=cfg.classifier.width,
        models=models,
        checkpoint_sha256=hashes,
    )
    results.to_json(layout.accuracy_json)
    atomic_write_text(layout.accuracy_md, results.markdown())
    record_time(run, "classifier_evaluate", time.perf_counter() - t0)
    return results


# ----------------------------------------------------------------------------- agents, evaluation
def agent_config(
    cfg: ExperimentConfig, agent: str, observation: str | None = None
) -> tuple[str, ExperimentConfig]:
    """The run's config with an agent preset (agent1..agent5) on top, optionally with another
    observation; returns the agent's folder name (``agent4`` or ``agent4-deployable``)."""
    from nbv.agent.sac import check_agent_name
    from nbv.run import overlay

    base, _, suffix = agent.partition("-")
    check_agent_name(base)
    if suffix and suffix not in OBSERVATIONS:
        raise ConfigError(
            f"--agent: invalid value {agent!r} (allowed: agent1..agent5, optionally with "
            f"-{', -'.join(OBSERVATIONS)})"
        )
    observation = observation or suffix or None
    acfg = overlay(cfg, base)
    name = agent_folder_name(base, observation or "", acfg.env.observation)
    if name != base:
        changes = [f"env.observation={observation}"]
        if acfg.agent.init_from:  # agent5 starts from agent4 with the same observation
            init = agent_folder_name(acfg.agent.init_from, observation or "", acfg.env.observation)
            changes.append(f"agent.init_from={init}")
        acfg = with_overrides(acfg, *changes)
    return name, acfg


def train_agent(
    cfg: ExperimentConfig,
    run: Path,
    agent: str,
    observation: str | None = None,
    n_envs: int | None = None,
) -> TrainingSummary:
    """Train one agent; ``n_envs`` (parallel environments) is an execution choice, not part of
    the run's config."""
    from nbv.agent.sac import train

    name, acfg = agent_config(cfg, agent, observation)
    if n_envs:
        acfg = with_overrides(acfg, f"agent.n_envs={n_envs}")
    t0 = time.perf_counter()
    summary = train(acfg, run, name, log=log)
    record_time(run, f"agent_{name}", time.perf_counter() - t0)
    return summary


def _reusable(files: Any, policy: str, inputs: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """A policy's finished evaluation, read once, if it can be reused, else None and why: its
    metrics.json is damaged, was computed from other checkpoints or another protocol, or its
    steps.csv (what the metrics were computed from, hashed in them) is missing or damaged.
    Each is rebuilt by evaluating again."""
    try:
        done = load_policy_metrics(files.metrics(policy))
    except DataError:
        return None, "its metrics.json is damaged"
    if done.get("inputs") != inputs:
        return None, "the checkpoints or the evaluation protocol changed since"
    steps = files.steps(policy)
    if "steps_sha256" in done and (
        not steps.exists() or file_sha256(steps) != done["steps_sha256"]
    ):
        return None, "its steps.csv is missing or damaged"
    return done, ""


def evaluation_starts_config(acfg: ExperimentConfig) -> ExperimentConfig:
    """The config the evaluation's start poses are drawn with: the validation starts' draw
    (:func:`nbv.agent.sac.validation_starts`) from another seed, ``eval.episodes_per_object``
    per object, so they are disjoint from the validation starts and the training episodes'
    (tests/test_protocol.py)."""
    return with_overrides(
        acfg,
        f"agent.val_episodes_per_object={acfg.eval.episodes_per_object}",
        f"seed={acfg.seed + 7919}",
    )


def evaluate_agent(cfg: ExperimentConfig, run: Path, agent: str) -> EvalSummary:
    """The agent and every baseline on the same saved start poses (one list per scene mode, so
    every agent of a mode and its baselines see the same starts): ``eval/<agent>/<policy>/``
    (steps.csv, metrics.json), figures and ``eval/<agent>/summary.json``.

    A policy's metrics are reused on a rerun only while the files they came from are unchanged
    (the classifier's and the agent's checkpoint hashes are stored with them).
    """
    from tqdm import tqdm

    from nbv.agent.sac import validation_starts
    from nbv.env import NextBestViewEnv
    from nbv.evaluate import plots
    from nbv.evaluate.metrics import evaluate_episodes, to_episodes
    from nbv.evaluate.rollout import rollout
    from nbv.policies import BASELINES, DESCRIPTIONS, knowledge

    name, acfg = agent_config(cfg, agent)
    # the paper's evaluation: fixed-length episodes, no stopping rule
    acfg = with_overrides(acfg, "env.confidence_threshold=0.0")
    e = acfg.eval  # its policy names are checked with the config (config.EVAL_POLICIES)
    layout = RunLayout(run)
    best = layout.agent(name).best
    if "agent" in e.policies and not best.exists():
        raise DataError(
            f"agent {name!r} is not trained in {str(run)!r}: run `nbv agent train --agent {agent} --run {run}` first"
        )
    t0 = time.perf_counter()
    env = NextBestViewEnv(acfg, run=run, threads=1)
    # the baselines command absolute poses: with a delta-mode agent they get an env of their
    # own that reads actions as poses (the same scene, classifier and starts)
    base_env = env
    files = layout.evaluation(name)
    classifier_hash = file_sha256(layout.classifier(acfg.env.classifier).best)
    try:
        if acfg.env.action_mode != "absolute" and any(p != "agent" for p in e.policies):
            base_env = NextBestViewEnv(
                with_overrides(acfg, "env.action_mode=absolute"), run=run, threads=1
            )
        starts = validation_starts(
            evaluation_starts_config(acfg), env.n_classes, layout.eval_starts(acfg.scene.mode)
        )
        results: dict[str, Any] = {}
        tour = None
        for policy_name in e.policies:
            # metrics of another protocol (results.EvalSummary.protocol) are redone
            inputs: dict[str, Any] = {"classifier_sha256": classifier_hash, "protocol": PROTOCOL}
            if policy_name == "agent":
                inputs["agent_sha256"] = file_sha256(best)
            if policy_name == "fixed_tour":
                inputs["tour"] = _tour_inputs(acfg, base_env, classifier_hash)
            if files.metrics(policy_name).exists():
                done, why = _reusable(files, policy_name, inputs)
                if done is not None:
                    results[policy_name] = done
                    continue
                log(f"[eval {name}/{policy_name}] {why}: evaluating again")
            if policy_name == "agent":
                from nbv.agent.backend import load_policy

                advice = (
                    f"retrain it: delete {str(layout.agent(name).dir)!r} and run `nbv agent "
                    f"train --agent {agent} --run {run}`"
                )
                policy: Any = load_policy(best, acfg, env, advice)  # no code from the file runs
            else:
                kwargs: dict[str, Any] = {}
                if policy_name == "fixed_tour":
                    tour = tour or _fixed_tour(acfg, run, name, base_env, classifier_hash)
                    kwargs["tour"] = tour
                policy = BASELINES[policy_name](
                    base_env,
                    seed=acfg.seed,
                    candidates=e.greedy_candidates,
                    steps=e.steps,
                    reach_tries=e.reach_tries,
                    **kwargs,
                )
            bar = tqdm(
                total=len(starts["object"]),
                desc=f"eval {name}/{policy_name}",
                unit="episode",
                disable=None,
            )
            policy_env = env if policy_name == "agent" else base_env
            rows = rollout(policy, policy_env, starts, e.steps, policy_name, progress=bar.update)
            bar.close()
            atomic_write_csv(files.steps(policy_name), rows)
            steps_hash = file_sha256(files.steps(policy_name))
            table = {k: np.array([r[k] for r in rows]) for k in rows[0]}
            metrics = evaluate_episodes(to_episodes(table), env.n_classes)
            metrics["description"] = DESCRIPTIONS.get(policy_name, policy_name)
            knows = knowledge(policy_name, acfg.env.observation)
            metrics["knows"], metrics["deployable"] = knows._asdict(), knows.deployable
            metrics["inputs"] = inputs
            metrics["steps_sha256"] = steps_hash  # what the metrics were computed from
            atomic_write_json(files.metrics(policy_name), metrics)
            results[policy_name] = metrics
    finally:
        env.close()
        if base_env is not env:
            base_env.close()
    names = env.scene.object_set.names
    plots.accuracy_vs_actions(
        {p: m["accuracy_vs_actions"] for p, m in results.items()},
        files.figure("accuracy_vs_actions.png"),
        f"{name}: accuracy after k actions ({cfg.name})",
        cis={p: m["accuracy_vs_actions_ci95"] for p, m in results.items()},
    )
    if "agent" in results:
        cm = np.array(results["agent"]["confusion_best_pose_oracle"])
        plots.confusion(
            cm,
            names,
            files.figure("agent_best_pose_confusion.png"),
            f"{name}: best pose (label-chosen, oracle)",
        )
        _best_pose_umap(
            files.steps("agent"),
            names,
            files.figure("agent_best_pose_umap.png"),
            f"{name}: best-pose outputs",
            cfg.seed,
        )
    paired, paired_by_k = {}, {}
    if "agent" in results:  # the agent against each baseline, episode by episode
        from nbv.evaluate.metrics import paired_difference

        agent = results["agent"]
        same = [
            p
            for p, m in results.items()
            if p != "agent" and m["episode_object"] == agent["episode_object"]
        ]
        paired = {
            p: paired_difference(agent["correct_fused"], results[p]["correct_fused"]) for p in same
        }
        paired_by_k = {
            p: [
                paired_difference(a, b)
                for a, b in zip(
                    agent["correct_fused_by_k"], results[p]["correct_fused_by_k"], strict=True
                )
            ]
            for p in same
        }
    label_free = {
        p: m["accuracy_vs_actions"]["fused"][-1]
        for p, m in results.items()
        if p != "agent" and m["deployable"]
    }
    strongest = max(label_free, key=lambda p: label_free[p]) if label_free else ""
    summary = EvalSummary(
        agent=name,
        preset=cfg.name,
        mode=acfg.scene.mode,
        classifier=acfg.env.classifier,
        observation=acfg.env.observation,
        episodes_per_object=e.episodes_per_object,
        steps=e.steps,
        greedy_candidates=e.greedy_candidates,
        policies={p: _headline(m) for p, m in results.items()},
        agent_minus_policy_fused=paired,
        agent_minus_policy_fused_by_k=paired_by_k,
        strongest_baseline=strongest,
        protocol=PROTOCOL,
    )
    summary.to_json(files.summary)
    _log_evaluation(layout, name, summary)
    record_time(run, f"eval_{name}", time.perf_counter() - t0)
    return summary


#: the fixed tour's selection rule: 2 = a turn within the new-view angle of one chosen before
#: adds nothing (tours of 1 were chosen without that)
TOUR_RULE = 2


def _tour_inputs(acfg: ExperimentConfig, env: Any, classifier_hash: str) -> dict[str, Any]:
    """What a fixed tour is chosen from: it is chosen again (and evaluated again) when any
    changes."""
    e = acfg.eval
    return {
        "classifier_sha256": classifier_hash,
        "protocol": PROTOCOL,
        "rule": TOUR_RULE,
        "steps": e.steps,
        "tour_candidates": e.tour_candidates,
        "seed": acfg.seed,
        "new_view_min_rotation_deg": env.new_view_thresholds()[0],
    }


def _fixed_tour(
    acfg: ExperimentConfig, run: Path, name: str, env: Any, classifier_hash: str
) -> dict[str, Any]:
    """The fixed tour of agent ``name``'s evaluation (``eval/<agent>/fixed_tour/tour.json``):
    chosen on the mode's validation starts (the agents' own, never the evaluation's) with the
    env's classifier; remade when the classifier changed."""
    from nbv.agent.sac import validation_starts
    from nbv.io import read_json
    from nbv.policies.tour import make_tour

    files = RunLayout(run).evaluation(name)
    path = files.dir / "fixed_tour" / "tour.json"
    inputs = _tour_inputs(acfg, env, classifier_hash)
    if path.exists():
        stored = read_json(path, "fixed tour")
        if isinstance(stored, dict) and stored.get("inputs") == inputs:
            return stored
    starts = validation_starts(
        acfg, env.n_classes, RunLayout(run).validation_starts(acfg.scene.mode)
    )
    log(f"[eval {name}/fixed_tour] choosing the tour on {len(starts['object'])} validation starts")
    tour = make_tour(env, starts, acfg.eval.steps, acfg.eval.tour_candidates, acfg.seed)
    tour["inputs"] = inputs
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, tour)
    return tour


def _log_evaluation(layout: RunLayout, agent: str, summary: EvalSummary) -> None:
    """The evaluation's headline numbers as TensorBoard scalars beside the agent's training
    (``agents/<agent>/tensorboard/evaluation``, tags ``eval/<number>/<policy>``, at the agent's
    training steps), so that runs compare in TensorBoard."""
    from torch.utils.tensorboard import SummaryWriter

    files = layout.agent(agent)
    steps = TrainingSummary.load(files.training).steps if files.training.exists() else 0
    writer = SummaryWriter(log_dir=str(files.tensorboard / "evaluation"))
    try:
        for policy, h in summary.policies.items():
            for key in ("accuracy_fused", "accuracy_most_confident", "accuracy_start_view"):
                writer.add_scalar(f"eval/{key}/{policy}", h[key], steps)
            writer.add_scalar(
                f"eval/new_views_per_episode/{policy}", h["new_views_per_episode"], steps
            )
            writer.add_scalar(f"eval/refused_actions/{policy}", h["refused_actions"], steps)
        for policy, d in summary.agent_minus_policy_fused.items():
            writer.add_scalar(f"eval/agent_minus_{policy}_fused", d["difference"], steps)
    finally:
        writer.close()


def _headline(m: dict[str, Any]) -> dict[str, Any]:
    av = m["accuracy_vs_actions"]
    keys = (
        "description",
        "knows",
        "deployable",
        "new_views_per_episode",
        "refused_actions",
        "out_of_view_actions",
        "renders_per_episode",
        "classifier_calls_per_episode",
        "ik_checks_per_episode",
        "no_candidate_actions",
        "accuracy_start_view",
        "accuracy_best_pose_oracle",
    )
    return {
        **{k: m[k] for k in keys},
        "cdiff": m["cdiff"]["mean"],
        "conf_true": m["conf_true"]["mean"],
        "accuracy_most_confident": av["most_confident"][-1],
        "accuracy_fused": av["fused"][-1],
        "accuracy_fused_ci95": m["accuracy_vs_actions_ci95"]["fused"][-1],
        "accuracy_fused_vs_actions": av["fused"],
    }


def read_steps(path: Path) -> dict[str, np.ndarray]:
    import csv

    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise DataError(f"{path} is empty; delete it and rerun the evaluation")
    out: dict[str, np.ndarray] = {}
    for k in rows[0]:
        vals = [r[k] for r in rows]
        try:
            out[RENAMED.get(k, k)] = np.array(
                [float(v) if v not in ("True", "False") else v == "True" for v in vals]
            )
        except ValueError:
            out[RENAMED.get(k, k)] = np.array(vals)
    return out


def _best_pose_umap(
    steps_csv: Path, names: tuple[str, ...], path: Path, title: str, seed: int
) -> None:
    from nbv.evaluate import plots
    from nbv.evaluate.metrics import best_step, to_episodes

    ep = to_episodes(read_steps(steps_csv))
    best = best_step(ep)
    probs = ep.probs[np.arange(len(best)), best]
    plots.umap_embedding(probs, ep.true, list(names), path, title, seed=seed)


# ----------------------------------------------------------------------------- reproduce
@dataclass(frozen=True)
class Task:
    """One resumable stage of ``nbv reproduce``: ``kind`` is the stage, ``arg`` its model or
    agent folder, ``needs`` the names of the tasks it reads from. :func:`study_tasks` lists those
    between the image sets and the report (the two stages every other one waits for)."""

    kind: Literal["images", "classifier", "classifier_evaluation", "agent", "evaluation", "report"]
    arg: str = ""
    needs: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return f"{self.kind} {self.arg}".strip()


def study_tasks(cfg: ExperimentConfig) -> list[Task]:
    """The study after the image sets, in the order one job runs it: the three classifiers, their
    evaluation, the agents, then each agent's evaluation with the baselines. ``needs`` is what
    each stage reads: a classifier (M_pre starts from M(S_objects)), an agent (agent5 starts
    from agent4), so stages without a path between them may run at once."""
    tasks = [
        Task("classifier", m, ("classifier objects",) if m == "robot_pre" else ())
        for m in MODEL_TRAIN_SET
    ]
    tasks.append(Task("classifier_evaluation", "", tuple(t.name for t in tasks)))
    names = {agent: agent_config(cfg, agent) for agent in cfg.reproduce.agents}
    trained = {name for name, _ in names.values()}
    for name, acfg in names.values():
        needs = [f"classifier {acfg.env.classifier}"]
        if acfg.agent.init_from in trained:
            needs.append(f"agent {acfg.agent.init_from}")
        tasks.append(Task("agent", name, tuple(needs)))
    tasks += [Task("evaluation", name, (f"agent {name}",)) for name, _ in names.values()]
    return tasks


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
    else:
        log(f"[reproduce] evaluation of {task.arg} and the baselines")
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


def reproduce(cfg: ExperimentConfig, run: Path, jobs: int = 1) -> tuple[Path, Path]:
    """The whole study in one resumable run folder: image sets -> the three classifiers ->
    their evaluation -> the agents -> evaluation with baselines -> report. Each stage resumes
    where it stopped, so the same command after a crash finishes the study. With ``jobs`` > 1
    the stages that do not depend on each other run at once (:func:`run_tasks`)."""
    t0 = time.perf_counter()
    log(f"[reproduce] preset {cfg.name}: image sets")
    generate_dataset(cfg, run)
    run_tasks(cfg, run, study_tasks(cfg), jobs)
    seconds = time.perf_counter() - t0
    record_time(run, f"reproduce_jobs{jobs}", seconds, RunLayout(run).wall_time)
    from nbv.evaluate.report import write_report

    paths = write_report(run)
    log(f"[reproduce] done in {seconds:.0f} s (this call, jobs {jobs})")
    return paths


def seed_run(runs: Path, seed: int) -> Path:
    """The run folder of ``seed`` in a sweep's folder."""
    return runs / f"seed-{seed}"


def sweep(
    config: str,
    overrides: Sequence[str],
    runs: Path,
    seeds: Sequence[int],
    jobs: int = 1,
) -> tuple[Path, Path]:
    """The study (:func:`reproduce`) for each seed, one after another, each in its own run
    folder ``runs/seed-K`` (a normal run: every command understands it, and it resumes), then
    the across-seed report in ``runs/``. A seed's run is exactly ``nbv reproduce --config CONFIG
    --set ... --set seed=K``."""
    from nbv.evaluate.report import write_sweep_report
    from nbv.run import RunLock, open_run

    folders = []
    for k, seed in enumerate(seeds):
        # a folder made before must hold the same study (open_run refuses another config)
        run, cfg = open_run(seed_run(runs, seed), config, [*overrides, f"seed={seed}"])
        log(f"[sweep] seed {seed} ({k + 1} of {len(seeds)}) -> {run}")
        lock = RunLock(run)
        try:
            reproduce(cfg, run, jobs)
        finally:
            lock.release()
        folders.append(run)
    return write_sweep_report(runs, folders)
