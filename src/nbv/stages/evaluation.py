"""An agent's evaluation (``eval/<agent>/``): the agent and every registered policy on the same
saved start poses, their metrics, figures and the summary the report reads."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import ExperimentConfig, with_overrides
from nbv.errors import DataError
from nbv.io import atomic_write_csv, atomic_write_json, file_sha256
from nbv.policies.registry import EvalContext
from nbv.policies.registry import policy as registered
from nbv.results import (
    RENAMED,
    EvalSummary,
    PolicyHeadline,
    TrainingSummary,
    load_policy_metrics,
)
from nbv.run import EvalFiles, RunLayout
from nbv.seeding import derived_seed
from nbv.stages import StageClock, log
from nbv.stages.agents import agent_config

#: The evaluation protocol (stored with every policy's metrics and the summary; metrics of
#: another are redone): 2 = issue 28's (IK-checked label-free baselines, look-ahead that never
#: commands a refused candidate, new views by env.new_view_min_*).
PROTOCOL = 2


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
    (:func:`nbv.agent.validation.validation_starts`) from another seed, ``eval.episodes_per_object``
    per object, so they are disjoint from the validation starts and the training episodes'
    (tests/test_protocol.py)."""
    return with_overrides(
        acfg,
        f"agent.val_episodes_per_object={acfg.eval.episodes_per_object}",
        f"seed={derived_seed(acfg.seed, 'evaluation_starts')}",
    )


def evaluation_config(cfg: ExperimentConfig, agent: str) -> tuple[str, ExperimentConfig]:
    """The agent's folder name and the config its evaluation runs with: the agent's, with the
    paper's fixed-length episodes (no stopping rule)."""
    name, acfg = agent_config(cfg, agent)
    return name, with_overrides(acfg, "env.confidence_threshold=0.0")


def baselines_key(acfg: ExperimentConfig) -> str:
    """What a baseline's episodes depend on in an evaluation config: all of it but the agent's
    own settings (``agent.*``, the observation it is given, the action mode it commands; the
    baselines command poses in an env of their own), so the agents of one scene mode share
    their baselines' episodes, byte for byte."""
    import json

    from nbv.config import to_dict

    d = to_dict(acfg)
    for key in ("agent", "reproduce"):
        d.pop(key, None)
    d["env"] = {k: v for k, v in d["env"].items() if k not in ("observation", "action_mode")}
    return json.dumps(d, sort_keys=True, default=str)


def evaluate_baselines(cfg: ExperimentConfig, run: Path, agent: str) -> None:
    """Every baseline of ``eval.policies`` for ``agent``'s evaluation, without the agent: they
    need only the agent's classifier, so the study runs them beside the agents' training, and
    :func:`evaluate_agent` (this agent's and every agent's with the same
    :func:`baselines_key`) then reuses them."""
    name, acfg = evaluation_config(cfg, agent)
    with StageClock(run, f"baselines_{name}") as clock:
        _, _, rolled_out = _evaluate(
            cfg, run, agent, name, acfg, [p for p in acfg.eval.policies if p != "agent"]
        )
        if rolled_out:  # a call that reused every baseline's episodes adds nothing to the time
            clock.worked()


def evaluate_agent(cfg: ExperimentConfig, run: Path, agent: str) -> EvalSummary:
    """The agent and every policy of ``eval.policies`` (:mod:`nbv.policies.registry`) on the
    same saved start poses (one list per scene mode, so every agent of a mode and its baselines
    see the same starts): ``eval/<agent>/<policy>/`` (steps.csv, metrics.json), figures and
    ``eval/<agent>/summary.json``.

    A policy's metrics are reused on a rerun only while the files they came from are unchanged
    (the classifier's and the agent's checkpoint hashes are stored with them); a baseline's
    are also taken from another agent's evaluation of the same :func:`baselines_key`.
    """
    name, acfg = evaluation_config(cfg, agent)
    layout = RunLayout(run)
    if "agent" in acfg.eval.policies and not layout.agent(name).best.exists():
        raise DataError(
            f"agent {name!r} is not trained in {str(run)!r}: run `nbv agent train --agent {agent} --run {run}` first"
        )
    with StageClock(run, f"eval_{name}") as clock:
        results, names, rolled_out = _evaluate(
            cfg, run, agent, name, acfg, list(acfg.eval.policies)
        )
        _figures(cfg, layout, name, names, results)
        summary = _summary(cfg, acfg, name, results)
        summary.to_json(layout.evaluation(name).summary)
        _log_evaluation(layout, name, summary)
        if rolled_out:  # a call that found every policy's episodes done adds nothing to the time
            clock.worked()
    return summary


def _evaluate(
    cfg: ExperimentConfig,
    run: Path,
    agent: str,
    name: str,
    acfg: ExperimentConfig,
    policies: list[str],
) -> tuple[dict[str, dict[str, Any]], tuple[str, ...], bool]:
    """``policies`` of ``agent``'s evaluation (folder ``name``, config ``acfg``:
    :func:`evaluation_config`) on its starts: each one's metrics (reused or computed), the
    object set's class names, and whether any policy was rolled out (not all reused)."""
    from nbv.agent.validation import validation_starts
    from nbv.env import NextBestViewEnv

    layout = RunLayout(run)
    sharing = _sharing(cfg, layout, name, acfg)
    env = NextBestViewEnv(acfg, run=run, threads=1)
    # the baselines command absolute poses: with a delta-mode agent they get an env of their
    # own that reads actions as poses (the same scene, classifier and starts)
    base_env = env
    mode = acfg.scene.mode
    try:
        if acfg.env.action_mode != "absolute" and any(p != "agent" for p in policies):
            base_env = NextBestViewEnv(
                with_overrides(acfg, "env.action_mode=absolute"), run=run, threads=1
            )
        ctx = EvalContext(
            cfg=acfg,
            env=base_env,
            agent=name,
            folder=layout.evaluation(name).dir,
            classifier_sha256=file_sha256(layout.classifier(acfg.env.classifier).best),
            protocol=PROTOCOL,
            validation_starts=lambda: validation_starts(
                acfg, env.n_classes, layout.validation_starts(mode)
            ),
            log=log,
        )
        starts = validation_starts(
            evaluation_starts_config(acfg), env.n_classes, layout.eval_starts(mode)
        )
        results, rolled_out = {}, False
        for p in policies:
            results[p], fresh = _evaluate_policy(p, ctx, sharing, run, agent, env, starts)
            rolled_out |= fresh
    finally:
        env.close()
        if base_env is not env:
            base_env.close()
    return results, env.scene.object_set.names, rolled_out


def _evaluate_policy(
    policy_name: str,
    ctx: EvalContext,
    sharing: list[EvalFiles],
    run: Path,
    agent: str,
    agent_env: Any,
    starts: dict[str, np.ndarray],
) -> tuple[dict[str, Any], bool]:
    """One policy on the evaluation's starts: its metrics, reused while what they were computed
    from is unchanged, else a rollout (``steps.csv``) and its metrics (``metrics.json``); and
    whether it was rolled out."""
    from tqdm import tqdm

    from nbv.evaluate.metrics import evaluate_episodes, to_episodes
    from nbv.evaluate.rollout import rollout

    acfg, name = ctx.cfg, ctx.agent
    layout = RunLayout(run)
    files = layout.evaluation(name)
    cls = registered(policy_name)
    # metrics of another protocol (results.EvalSummary.protocol) are redone
    inputs: dict[str, Any] = {"classifier_sha256": ctx.classifier_sha256, "protocol": PROTOCOL}
    if policy_name == "agent":
        inputs["agent_sha256"] = file_sha256(layout.agent(name).best)
    inputs.update(cls.inputs(ctx))
    if files.metrics(policy_name).exists():
        done, why = _reusable(files, policy_name, inputs)
        if done is not None:
            return done, False
        log(f"[eval {name}/{policy_name}] {why}: evaluating again")
    if policy_name == "agent":
        from nbv.agent.backend import load_policy

        advice = (
            f"retrain it: delete {str(layout.agent(name).dir)!r} and run `nbv agent "
            f"train --agent {agent} --run {run}`"
        )
        # no code from the file runs
        policy: Any = load_policy(layout.agent(name).best, acfg, agent_env, advice)
        env = agent_env
    else:
        shared = _from_another_agent(policy_name, sharing, files, inputs)
        if shared is not None:
            return shared, False
        policy, env = cls.build(ctx), ctx.env
    bar = tqdm(
        total=len(starts["object"]), desc=f"eval {name}/{policy_name}", unit="episode", disable=None
    )
    rows = rollout(policy, env, starts, acfg.eval.steps, policy_name, progress=bar.update)
    bar.close()
    atomic_write_csv(files.steps(policy_name), rows)
    table = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    metrics = evaluate_episodes(to_episodes(table), env.n_classes)
    metrics["description"] = cls.description
    knows = cls.knowledge(acfg.env.observation)
    metrics["knows"], metrics["deployable"] = knows._asdict(), knows.deployable
    metrics["inputs"] = inputs
    # what the metrics were computed from
    metrics["steps_sha256"] = file_sha256(files.steps(policy_name))
    atomic_write_json(files.metrics(policy_name), metrics)
    return metrics, True


def _sharing(
    cfg: ExperimentConfig, layout: RunLayout, name: str, acfg: ExperimentConfig
) -> list[EvalFiles]:
    """The other agents' evaluation folders of this run whose evaluation config has the same
    :func:`baselines_key` as ``acfg``: their baselines are this evaluation's episodes."""
    from nbv.errors import ConfigError

    mine, out = baselines_key(acfg), []
    for files in layout.all_evaluations():
        if files.dir.name == name:
            continue
        try:
            if baselines_key(evaluation_config(cfg, files.dir.name)[1]) == mine:
                out.append(files)
        except ConfigError:  # a folder that is no agent's (made by a tool)
            continue
    return out


def _from_another_agent(
    policy_name: str, sharing: list[EvalFiles], ours: EvalFiles, inputs: dict[str, Any]
) -> dict[str, Any] | None:
    """A baseline's evaluation taken from one of the ``sharing`` folders (:func:`_sharing`)
    whose metrics were computed from the same inputs (checked as a rerun's are): its steps.csv
    and metrics.json copied, byte for byte (and the fixed tour's tour.json). None when there is
    none."""
    from nbv.io import atomic_write_bytes

    for files in sharing:
        if not files.metrics(policy_name).exists():
            continue
        done, _ = _reusable(files, policy_name, inputs)
        if done is None:
            continue
        copies = [files.steps(policy_name), files.metrics(policy_name)]
        if policy_name == "fixed_tour":
            copies.append(files.dir / "fixed_tour" / "tour.json")
        for src in copies:
            if src.exists():
                dst = ours.dir / src.relative_to(files.dir)
                dst.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(dst, src.read_bytes())
        log(
            f"[eval {ours.dir.name}/{policy_name}] the same episodes as {files.dir.name}'s: "
            "taken from it"
        )
        return done
    return None


def _figures(
    cfg: ExperimentConfig,
    layout: RunLayout,
    name: str,
    names: tuple[str, ...],
    results: dict[str, dict[str, Any]],
) -> None:
    """Accuracy after k actions for every policy; the agent's best-pose confusion and UMAP."""
    from nbv.evaluate import plots

    files = layout.evaluation(name)
    plots.accuracy_vs_actions(
        {p: m["accuracy_vs_actions"] for p, m in results.items()},
        files.figure("accuracy_vs_actions.png"),
        f"{name}: accuracy after k actions ({cfg.name})",
        cis={p: m["accuracy_vs_actions_ci95"] for p, m in results.items()},
    )
    if "agent" not in results:
        return
    plots.confusion(
        np.array(results["agent"]["confusion_best_pose_oracle"]),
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


def _summary(
    cfg: ExperimentConfig, acfg: ExperimentConfig, name: str, results: dict[str, dict[str, Any]]
) -> EvalSummary:
    """The evaluation's summary: every policy's headline, the agent minus each baseline paired
    on the same starts (after all actions and after each k) and the strongest label-free
    baseline."""
    from nbv.evaluate.metrics import paired_difference

    paired, paired_by_k = {}, {}
    if "agent" in results:  # the agent against each baseline, episode by episode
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
    e = acfg.eval
    return EvalSummary(
        agent=name,
        preset=cfg.name,
        mode=acfg.scene.mode,
        classifier=acfg.env.classifier,
        observation=acfg.env.observation,
        episodes_per_object=e.episodes_per_object,
        steps=e.steps,
        greedy_candidates=e.greedy_candidates,
        policies={p: PolicyHeadline.from_metrics(m) for p, m in results.items()},
        agent_minus_policy_fused=paired,
        agent_minus_policy_fused_by_k=paired_by_k,
        strongest_baseline=max(label_free, key=lambda p: label_free[p]) if label_free else "",
        protocol=PROTOCOL,
    )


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
            for key in (
                "accuracy_fused",
                "accuracy_most_confident",
                "accuracy_start_view",
                "new_views_per_episode",
                "refused_actions",
            ):
                writer.add_scalar(f"eval/{key}/{policy}", getattr(h, key), steps)
        for policy, d in summary.agent_minus_policy_fused.items():
            writer.add_scalar(f"eval/agent_minus_{policy}_fused", d["difference"], steps)
    finally:
        writer.close()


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
