"""``report.md`` and a self-contained ``report.html`` of a run: the paper's three tables with our
numbers beside the paper's, the label-free decision table, all figures, wall times, the machine."""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from nbv import paper
from nbv.errors import ConfigError, DataError
from nbv.io import atomic_write_text
from nbv.machine import machine_info
from nbv.paper import MODEL_LABELS
from nbv.policies.registry import find
from nbv.results import (
    EvalSummary,
    ImageSetManifest,
    PolicyHeadline,
    TrainingSummary,
    load_policy_metrics,
    policy_folder,
)
from nbv.run import RunLayout

#: The machine section of the report: these keys of :func:`nbv.machine.machine_info`.
MACHINE_KEYS = ("platform", "processor", "cpu_cores", "python", "torch", "cuda")


def _load(path: Path) -> Any:
    from nbv.io import read_json

    return read_json(path, "run file") if path.exists() else None


def _ci(h: PolicyHeadline) -> str:
    ci = h.accuracy_fused_ci95 or [None, None]
    if ci[0] is None or ci[1] is None:
        return ""
    return f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def figure_grid(
    run: Path, figures: list[tuple[str, Path]], summary: str, per_row: int = 3
) -> list[str]:
    """Figures side by side (``per_row`` to a row) in a collapsed block, so that the tables stay
    at the top of the report; raw HTML, which both GitHub and report.html show."""
    present = [(alt, p) for alt, p in figures if p.exists()]
    if not present:
        return []
    width = f"{100 // per_row - 1}%"
    imgs = [
        f'<img src="{html.escape(str(p.relative_to(run)))}" alt="{html.escape(alt)}" '
        f'title="{html.escape(alt)}" width="{width}">'
        for alt, p in present
    ]
    return [
        f"<details><summary>{html.escape(summary)} ({len(imgs)})</summary>",
        "",
        *imgs,
        "",
        "</details>",
        "",
    ]


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _class_names(run: Path) -> list[str]:
    path = RunLayout(run).manifest
    return ImageSetManifest.load(path).class_names if path.exists() else []


#: the numbers of actions the across-seed tables show (those that a study's episodes have)
SEED_KS = (1, 2, 3, 5, 10)


def _t_interval(values: list[float]) -> tuple[float, float, float] | None:
    """Mean and 95 % t-interval over seeds (None for the interval with one value)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        return None
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return float(v.mean()), float(v.mean() - half), float(v.mean() + half)


#: what the across-seed tables read of each policy's metrics.json
SEED_KEYS = ("refused_actions", "new_views_per_episode")

_PerRun = list[dict[str, dict[str, dict[str, Any]]]]


def run_evaluations(run: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """What the across-seed tables read of one run: agent -> policy -> its accuracy curves by
    decision rule (after k = 0..T actions), whether it is label-free (``deployable``) and the
    :data:`SEED_KEYS` it has, each evaluation's metrics read once (a run digest keeps this:
    :class:`nbv.evaluate.results_doc.RunDigest`)."""
    by_agent: dict[str, dict[str, dict[str, Any]]] = {}
    for files in RunLayout(run).all_evaluations():
        if not files.summary.exists():
            continue
        s = EvalSummary.load(files.summary)
        for policy in s.policies:
            path = files.metrics(policy_folder(s.protocol, policy))
            if path.exists():
                m = load_policy_metrics(path)
                kept = {k: m[k] for k in SEED_KEYS if k in m}
                by_agent.setdefault(s.agent, {})[policy] = {
                    **kept,
                    "deployable": bool(m.get("deployable", False)),
                    "curves": m["accuracy_vs_actions"],
                }
    return by_agent


def _seed_metrics(runs: list[Path]) -> _PerRun:
    """:func:`run_evaluations` of each run."""
    return [run_evaluations(r) for r in runs]


def _curves(per_run: _PerRun, rule: str) -> list[dict[str, dict[str, list[float]]]]:
    """Per run: agent -> policy -> its accuracy curve with decision ``rule`` (fused,
    most_confident), where its metrics have it."""
    return [
        {
            agent: {
                policy: m["curves"][rule] for policy, m in by_policy.items() if rule in m["curves"]
            }
            for agent, by_policy in by_agent.items()
        }
        for by_agent in per_run
    ]


def _across_runs(
    per_run: list[dict[str, dict[str, list[float]]]],
) -> dict[str, dict[str, list[list[float]]]]:
    """agent -> policy -> the curves of the runs that have it, in run order."""
    out: dict[str, dict[str, list[list[float]]]] = {}
    for by_agent in per_run:
        for agent, by_policy in by_agent.items():
            for policy, curve in by_policy.items():
                out.setdefault(agent, {}).setdefault(policy, []).append(curve)
    return out


def _paired(
    per_run: list[dict[str, dict[str, list[float]]]],
) -> list[dict[str, dict[str, list[float]]]]:
    """Per run: agent -> policy -> the agent's fused accuracy minus the policy's after each k.
    One evaluation has the same start poses for all its policies, so the difference of the
    accuracies is the mean paired difference. Only evaluations that have the agent."""
    return [
        {
            agent: {
                policy: [a - b for a, b in zip(by_policy["agent"], curve, strict=True)]
                for policy, curve in by_policy.items()
                if policy != "agent"
            }
            for agent, by_policy in by_agent.items()
            if "agent" in by_policy
        }
        for by_agent in per_run
    ]


def _ks(curves: list[list[float]]) -> list[int]:
    steps = min(len(c) for c in curves) - 1
    return [k for k in SEED_KS if k < steps] + [steps]


def _level_cell(vals: list[float], scale: float = 100.0) -> str:
    """The mean [t-interval] of ``vals`` times ``scale`` (fractions as %), or the one value."""
    ci = _t_interval(vals)
    if ci is None:
        return f"{scale * np.mean(vals):.1f}"
    return f"{scale * ci[0]:.1f} [{scale * ci[1]:.1f}, {scale * ci[2]:.1f}]"


def _difference_cell(vals: list[float]) -> str:
    each = ", ".join(f"{100 * v:+.1f}" for v in vals)
    ci = _t_interval(vals)
    if ci is None:
        return each
    cell = f"{100 * ci[0]:+.1f} [{100 * ci[1]:+.1f}, {100 * ci[2]:+.1f}]"
    return f"{each}: " + (f"**{cell}**" if ci[1] > 0 else cell)


def _seed_rows(
    curves: dict[str, dict[str, list[list[float]]]],
    ks: list[int],
    cell: Callable[[list[float]], str],
) -> list[str]:
    """One table row per agent and policy: the runs' values after each k, made into a cell."""
    return [
        f"| {agent} | {policy} | {len(cs)} | "
        + " | ".join(cell([c[k] for c in cs]) for k in ks)
        + " |"
        for agent, by_policy in sorted(curves.items())
        for policy, cs in sorted(by_policy.items())
    ]


#: a curve over runs for a figure: the mean after k = 0..T, its 95 % t-interval (None with
#: one run) and the number of runs
SeedCurve = tuple[list[float], list[float] | None, list[float] | None, int]


def _deployable(per_run: _PerRun) -> set[tuple[str, str]]:
    """(agent, policy) of the runs' label-free policies (no label, no look-ahead)."""
    return {
        (agent, policy)
        for by_agent in per_run
        for agent, by_policy in by_agent.items()
        for policy, m in by_policy.items()
        if m.get("deployable")
    }


def seed_curves(runs: list[Path]) -> dict[str, dict[str, SeedCurve]]:
    """deployable agent -> the agent and its label-free baselines (those every run of the agent
    has) -> the fused accuracy after k actions over the runs (:data:`SeedCurve`): what the
    seed tables give at a few k, for a figure."""
    return seed_curves_of(_seed_metrics(runs))


def seed_curves_of(per_run: _PerRun) -> dict[str, dict[str, SeedCurve]]:
    """:func:`seed_curves` of the runs' :func:`run_evaluations`."""
    acc = _across_runs(_curves(per_run, "fused"))
    deployable = _deployable(per_run)
    out: dict[str, dict[str, SeedCurve]] = {}
    for agent, by_policy in sorted(acc.items()):
        if (agent, "agent") not in deployable:
            continue
        n = len(by_policy["agent"])
        kept = ["agent", *(p for p in by_policy if p != "agent")]
        out[agent] = {}
        for p in kept:
            cs = by_policy[p]
            if (agent, p) not in deployable or len(cs) != n:
                continue
            after = [[c[k] for c in cs] for k in range(min(len(c) for c in cs))]
            mean = [float(np.mean(v)) for v in after]
            cis = [ci for v in after if (ci := _t_interval(v)) is not None]  # none with 1 run
            lo, hi = ([ci[1] for ci in cis], [ci[2] for ci in cis]) if cis else (None, None)
            out[agent][p] = (mean, lo, hi, n)
    return out


def seed_table(runs: list[Path]) -> list[str]:
    """Across runs that differ only in their seed: each agent's and policy's label-free
    accuracy after k actions (fused probabilities; the most confident single view), its refused
    actions and new views per episode, and each agent minus every other policy of its
    evaluation (fused), paired on each run's start poses; each seed's value, the mean and a
    95 % t-interval over the runs."""
    return seed_table_of(_seed_metrics(runs))


def seed_table_of(per_run: _PerRun) -> list[str]:
    """:func:`seed_table` of the runs' :func:`run_evaluations`."""
    fused = _curves(per_run, "fused")
    acc = _across_runs(fused)
    if not acc:
        return ["No evaluation in these runs yet.", ""]
    ks = _ks([c for by_policy in acc.values() for cs in by_policy.values() for c in cs])
    head = " | ".join(f"k = {k}" for k in ks)
    rule = "|".join("---" for _ in ks)
    over = (
        f"over {len(per_run)} runs (seeds): mean [95 % t-interval over the runs]"
        if len(per_run) > 1
        else "from one run (one seed: no interval over seeds)"
    )
    lines = [
        f"Accuracy % after k actions, fused probabilities (label-free), {over}.",
        "",
        f"| agent | policy | runs | {head} |",
        f"|---|---|---|{rule}|",
        *_seed_rows(acc, ks, _level_cell),
    ]
    confident = _across_runs(_curves(per_run, "most_confident"))
    if confident:
        lines += [
            "",
            "Accuracy % after k actions, the most confident single view so far (label-free), "
            f"{over}.",
            "",
            f"| agent | policy | runs | {head} |",
            f"|---|---|---|{rule}|",
            *_seed_rows(confident, ks, _level_cell),
        ]
    lines += _refusal_rows(per_run, over)
    diffs = _across_runs(_paired(fused))
    strongest = _strongest_over_runs(per_run, acc)
    if strongest and diffs:
        head_rows = {a: {p: diffs[a][p]} for a, p in strongest.items() if p in diffs.get(a, {})}
        lines = [
            *_seed_verdicts(head_rows, ks),
            *_seed_reach(acc, _deployable(per_run)),
            "Each deployable agent minus its strongest label-free baseline (no label, no simulator "
            "look-ahead; the one with the highest mean fused accuracy after all actions over the "
            "runs), points of fused accuracy after k actions, paired on each run's start poses: "
            "each run's difference, then mean [95 % t-interval over the runs]; **bold**: the "
            "interval is above zero.",
            "",
            f"| agent | minus | runs | {head} |",
            f"|---|---|---|{rule}|",
            *_seed_rows(head_rows, ks, _difference_cell),
            "",
            *_best_at_each_k_rows(per_run, acc, diffs, ks, strongest),
            *lines,
        ]
    if diffs:
        lines += [
            "",
            "The agent minus each other policy of its evaluation, points of fused accuracy after "
            "k actions, paired on each run's start poses: each run's difference (in the order "
            "the runs were given), then mean [95 % t-interval over the runs]; **bold**: the "
            "interval is above zero.",
            "",
            f"| agent | minus | runs | {head} |",
            f"|---|---|---|{rule}|",
            *_seed_rows(diffs, ks, _difference_cell),
        ]
    return lines + [""]


def _seed_verdicts(head_rows: dict[str, dict[str, list[list[float]]]], ks: list[int]) -> list[str]:
    """One plain sentence per deployable agent: after which k it beats its strongest label-free
    baseline over the runs (the 95 % t-interval over seeds above zero), trails it, or neither
    (:func:`_verdict`); none with fewer than two runs (no interval)."""
    out = []
    for agent, by_policy in sorted(head_rows.items()):
        for policy, curves in by_policy.items():
            cis = [(k, _t_interval([c[k] for c in curves])) for k in ks]
            diffs = [
                (k, {"difference": ci[0], "ci95": [ci[1], ci[2]]})
                for k, ci in cis
                if ci is not None
            ]
            if diffs:
                why = "95 % t-intervals over the seeds of the paired differences"
                out += [f"Over {len(curves)} seeds: " + _verdict(agent, policy, diffs, why), ""]
    return out


#: the fused accuracy whose first action count the across-seed tables name (issue 30's goal)
REACH_ACCURACY = 0.95


def _first_reaching(curve: list[float], level: float) -> int | None:
    """The first k >= 1 after which ``curve`` is at least ``level`` (None: never)."""
    return next((k for k in range(1, len(curve)) if curve[k] >= level - 1e-9), None)


def _seed_reach(
    acc: dict[str, dict[str, list[list[float]]]],
    deployable: set[tuple[str, str]],
    level: float = REACH_ACCURACY,
) -> list[str]:
    """One sentence per deployable agent: after how many actions its fused accuracy, the mean
    over the runs, first reaches ``level``, and after how many each run's does."""
    out = []
    for agent, by_policy in sorted(acc.items()):
        curves = by_policy.get("agent", [])
        if (agent, "agent") not in deployable or not curves:
            continue
        steps = min(len(c) for c in curves) - 1
        mean = [float(np.mean([c[k] for c in curves])) for k in range(steps + 1)]
        at = _first_reaching(mean, level)
        pct = f"{100 * level:.0f} %"
        said = (
            f"reaches {pct} fused accuracy after k = {at} actions"
            if at is not None
            else f"does not reach {pct} fused accuracy within {steps} actions"
        )
        if len(curves) == 1:
            out += [f"In one run: {agent} {said}.", ""]
            continue
        each = [_first_reaching(c[: steps + 1], level) for c in curves]
        each_text = ", ".join("-" if k is None else str(k) for k in each)
        never = f"; -: not within {steps}" if None in each else ""
        said += f" (the mean over the seeds; each seed after k = {each_text}{never})"
        out += [f"Over {len(curves)} seeds: {agent} {said}.", ""]
    return out


def _best_at_each_k_rows(
    per_run: _PerRun,
    acc: dict[str, dict[str, list[list[float]]]],
    diffs: dict[str, dict[str, list[list[float]]]],
    ks: list[int],
    strongest: dict[str, str],
) -> list[str]:
    """Each deployable agent minus the label-free baseline with the highest mean fused accuracy
    after each k (which may differ from k to k): the stricter reading of "the strongest", for
    the agents where it is not ``strongest`` (after all actions) at every k."""
    best = {k: _strongest_over_runs(per_run, acc, k) for k in ks}
    rows = []
    for agent in sorted(best[ks[-1]]):
        picks = [best[k].get(agent, "") for k in ks]
        if any(p not in diffs.get(agent, {}) for p in picks):
            continue
        if all(p == strongest.get(agent) for p in picks):
            continue  # the table above already is this one
        cells = [
            f"{p}: {_difference_cell([c[k] for c in diffs[agent][p]])}"
            for k, p in zip(ks, picks, strict=True)
        ]
        rows.append(f"| {agent} | {len(diffs[agent][picks[0]])} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    head = " | ".join(f"k = {k}" for k in ks)
    return [
        "The same agents minus the label-free baseline that is strongest after each k (the "
        "highest mean fused accuracy after k actions over the runs, picked at each k after "
        "looking, so it may differ from k to k and favours the baselines): that baseline, each "
        "run's difference, then mean [95 % t-interval over the runs].",
        "",
        f"| agent | runs | {head} |",
        f"|---|---|{'|'.join('---' for _ in ks)}|",
        *rows,
        "",
    ]


def _strongest_over_runs(
    per_run: _PerRun, acc: dict[str, dict[str, list[list[float]]]], k: int = -1
) -> dict[str, str]:
    """deployable agent -> its strongest label-free baseline over the runs: of the deployable
    policies other than the agent that every run of the agent has, the highest mean fused
    accuracy after all actions (after ``k`` actions where given; a tie: the first in the
    evaluation's order)."""
    deployable = _deployable(per_run)
    out = {}
    for agent, by_policy in acc.items():
        runs = len(by_policy.get("agent", []))
        means = {  # only baselines of every run the agent is in: the same runs compared
            p: float(np.mean([c[k] for c in cs]))
            for p, cs in by_policy.items()
            if p != "agent" and (agent, p) in deployable and len(cs) == runs
        }
        if means and runs and (agent, "agent") in deployable:
            out[agent] = max(means, key=lambda p: means[p])  # a tie: the first in eval order
    return out


def _refusal_rows(per_run: _PerRun, over: str) -> list[str]:
    """The refused actions (% of all actions) and the new views per episode of each agent and
    policy across the runs whose metrics have both (the column "runs" counts them)."""
    both: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for by_agent in per_run:
        for agent, by_policy in by_agent.items():
            for policy, m in by_policy.items():
                if all(k in m for k in SEED_KEYS):
                    value = (m["refused_actions"], m["new_views_per_episode"])
                    both.setdefault(agent, {}).setdefault(policy, []).append(value)
    if not both:
        return []
    return [
        "",
        f"Refused actions (% of the actions) and new views per episode, {over}.",
        "",
        "| agent | policy | runs | refused % | new views per episode |",
        "|---|---|---|---|---|",
        *(
            f"| {agent} | {policy} | {len(vs)} | {_level_cell([v[0] for v in vs])} | "
            f"{_level_cell([v[1] for v in vs], 1.0)} |"
            for agent, by_policy in sorted(both.items())
            for policy, vs in sorted(by_policy.items())
        ),
    ]


def classifier_table(run: Path) -> list[str]:
    """The classifiers' test accuracy from ``classifiers/accuracy.json``, read checked (a damaged
    file is a one-line error that says how to rebuild it), with a line naming any model whose
    checkpoint changed since the numbers were computed."""
    from nbv.io import file_sha256
    from nbv.results import ClassifierAccuracy

    layout = RunLayout(run)
    again = f"rerun `nbv classifier evaluate --run {run}` (or `nbv reproduce`)"
    record = ClassifierAccuracy.load(layout.accuracy_json, advice=f"{again} to rebuild it")
    out = [record.markdown().strip(), ""]
    stale = [
        MODEL_LABELS[m]
        for m, h in record.checkpoint_sha256.items()
        if not layout.classifier(m).best.exists() or file_sha256(layout.classifier(m).best) != h
    ]
    if stale:
        out += [
            f"**These numbers are of an older checkpoint of {', '.join(stale)}** (its best.pt "
            f"changed since): {again}.",
            "",
        ]
    return out


def build_markdown(run: Path, seeds: list[Path] | None = None) -> str:
    import yaml

    layout = RunLayout(run)
    stored = yaml.safe_load(layout.config.read_text()) if layout.config.exists() else None
    preset = stored.get("name") if isinstance(stored, dict) else None
    name = html.escape(str(preset) if preset else run.name)
    # text that comes from file or folder names is escaped: the HTML page must not run it
    out = [f"# nbv report: {name} ({html.escape(str(run))})", ""]
    out += [
        f"Preset `{name}`. Numbers from a reduced preset ({', '.join(REDUCED_PRESETS)}) are not the paper's scale; the paper's "
        "numbers are in brackets or in their own column. Which observation each agent used, and whether a "
        "number needs the true label, is stated with it.",
        "",
    ]
    summaries = [
        EvalSummary.load(e.summary) for e in layout.all_evaluations() if e.summary.exists()
    ]
    if summaries:  # the comparison that matters comes first; the paper's tables follow
        out += headline(summaries, str(preset) if preset else None)
    out += ["## 1. Classifiers (paper Table I)", ""]
    if layout.accuracy_json.exists():
        out += classifier_table(run)
        figures = [
            (
                f"{MODEL_LABELS[model]} on the {s} test set: {kind}",
                layout.classifier(model).test_file(s, kind),
            )
            for kind in ("confusion", "umap")
            for model in ("objects", "robot", "robot_pre")
            for s in ("objects", "robot")
        ]
        out += figure_grid(run, figures, "confusion matrices and UMAP embeddings of the test sets")
    else:
        out += [
            "No classifier evaluated yet (`nbv classifier evaluate`); the paper's accuracy (%):",
            "",
            "| model | object-only set (S_objects) | robot set (S_robot) |",
            "|---|---|---|",
        ]
        out += [
            f"| {MODEL_LABELS[m]} | {v['objects']:.2f} | {v['robot']:.2f} |"
            for m, v in paper.ACCURACY.items()
        ]
        out.append("")

    out += ["## 2. Agents (paper Table II)", ""]
    agents = [a.training for a in layout.all_agents() if a.training.exists()]
    if agents:
        out += [
            "| agent | classifier | mode | steps/episode | observation | steps trained | steps/s | validation mean C_diff (final / best model) | fused C_diff (final / best model) | best model picked by |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]

        def pair(final: float | None, best: float | None) -> str:
            return "-" if final is None or best is None else f"{final:+.3f} / {best:+.3f}"

        for f in agents:
            t = TrainingSummary.load(f)
            out.append(
                f"| {t.agent} | {t.classifier} | {t.mode} | {t.steps_per_episode} | {t.observation} | "
                f"{t.steps} | {t.steps_per_second_this_call} | "
                f"{pair(t.final_validation_mean_cdiff, t.best_validation_mean_cdiff)} | "
                f"{pair(t.final_validation_fused_cdiff, t.best_validation_fused_cdiff)} | "
                f"{t.select_by} |"
            )
        out += ["", f"The paper trained each agent for {paper.SAC.total_steps:,} steps.", ""]
        if layout.validation_figure.exists():
            out += [f"![validation curves]({layout.validation_figure.relative_to(run)})", ""]
    else:
        out += ["(no agent trained yet)", ""]

    out += ["## 3. Evaluation", ""]
    if not summaries:
        out += headline(summaries)  # says what to run
    for summary in summaries:
        out += agent_section(run, summary)
    if seeds:
        out += ["### Across seeds", "", *seed_table([run, *seeds])]

    out += ["## 4. Wall time per stage", ""]
    timings = _load(layout.timings) or {}
    if timings:
        out += ["| stage | seconds |", "|---|---|"] + [
            f"| {k} | {v:.1f} |" for k, v in timings.items()
        ]
        out += [f"| **sum of stages** | **{sum(timings.values()):.1f}** |", ""]
    walls = _load(layout.wall_time) or {}
    if walls:  # per `--jobs` value: stages run at once with jobs > 1, so the sum exceeds the wall
        out += [
            "`nbv reproduce` wall time (s, summed over its calls): "
            + ", ".join(
                f"{v:.1f} with --jobs {k.removeprefix('reproduce_jobs')}" for k, v in walls.items()
            ),
            "",
        ]
    info = machine_info(libraries=False)
    mach = {k: info[k] for k in MACHINE_KEYS}
    out += ["## 5. Machine", "", *[f"- {k}: {v}" for k, v in mach.items()], ""]
    return "\n".join(out) + "\n"


def _knows(h: PolicyHeadline) -> str:
    k = h.knows
    used = [
        label
        for key, label in (
            ("label_in_observation", "label in its observation"),
            ("label_in_choice", "label in its choice"),
            ("simulator_look_ahead", "simulator look-ahead"),
        )
        if k[key]
    ]
    return "deployable" if not used else "uses " + ", ".join(used)


#: the numbers of actions the headline compares the agent with the strongest baseline after
HEADLINE_KS = (1, 2, 3)


def strongest_baseline(s: EvalSummary) -> str:
    """The label-free baseline (deployable, not the agent) of an evaluation with the highest
    fused accuracy after all actions ('' if none)."""
    if s.strongest_baseline:
        return s.strongest_baseline
    label_free = {p: h for p, h in s.policies.items() if p != "agent" and h.deployable}
    return max(label_free, key=lambda p: label_free[p].accuracy_fused) if label_free else ""


def _diff_cell(d: dict[str, Any] | None) -> str:
    if not d:
        return "-"
    cell = f"{100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]"
    return f"**{cell}**" if d["ci95"][0] > 0 else cell


def _verdict(
    agent: str,
    best: str,
    diffs: list[tuple[int, dict[str, Any]]],
    intervals: str = "paired 95 % intervals over the start poses",
) -> str:
    """One plain sentence: after which action counts the agent beats ``best`` (paired interval
    above zero), trails it (below zero), or neither."""
    ahead = [k for k, d in diffs if d["ci95"][0] > 0]
    behind = [k for k, d in diffs if d["ci95"][1] < 0]
    ks = ", ".join(str(k) for k, _ in diffs)
    if len(ahead) == len(diffs):
        return f"{agent} beats {best}, the strongest label-free baseline, after k = {ks} actions."
    parts = []
    if ahead:
        parts.append(f"beats it after k = {', '.join(map(str, ahead))}")
    if behind:
        parts.append(f"is behind it after k = {', '.join(map(str, behind))}")
    rest = [k for k, _ in diffs if k not in ahead and k not in behind]
    if rest:
        parts.append(f"shows no detected difference after k = {', '.join(map(str, rest))}")
    return (
        f"{agent} does not beat {best}, the strongest label-free baseline, at every k: it "
        + "; ".join(parts)
        + f" actions ({intervals})."
    )


#: the presets too small for the comparison to mean much (the report says so)
REDUCED_PRESETS = ("quick", "tiny")


def headline(summaries: list[EvalSummary], preset: str | None = None) -> list[str]:
    """The comparison that matters: each deployable agent against the strongest label-free
    baseline of its evaluation (highest fused accuracy after all actions), paired after k = 1,
    2, 3 and all actions, in one sentence and a table; then every label-free policy (and the
    look-ahead greedy, named as using the simulator) after all actions. At a reduced
    ``preset`` where an agent does not beat it at every k, one more sentence points to the
    standard preset."""
    out: list[str] = []
    rows: list[str] = []
    strict: list[str] = []
    beaten_everywhere = True
    for s in summaries:
        if s.observation != "deployable" or "agent" not in s.policies:
            continue
        best = strongest_baseline(s)
        if not best:
            continue
        a, b = s.policies["agent"], s.policies[best]
        by_k = s.agent_minus_policy_fused_by_k.get(best, [])
        ks = [k for k in HEADLINE_KS if k < s.steps] + [s.steps]
        diffs = [(k, by_k[k]) for k in ks if k < len(by_k)]
        if diffs:
            out += [_verdict(s.agent, best, diffs), ""]
            beaten_everywhere &= all(d["ci95"][0] > 0 for _, d in diffs)
        for k in ks:
            rows.append(
                f"| {s.mode} | {s.agent} | {best} | {k} | "
                f"{_pct(a.fused_after(k, s.steps))} | {_pct(b.fused_after(k, s.steps))} | "
                f"{_diff_cell(by_k[k] if k < len(by_k) else None)} |"
            )
        per_k = _strongest_at_each_k(s, ks)
        if any(p != best for _, p, _ in per_k):
            cells = ", ".join(f"{p} after {k} ({_diff_cell(d)})" for k, p, d in per_k)
            strict += [
                f"{s.agent} minus the label-free baseline strongest after each k: {cells}.",
                "",
            ]
    if not rows:
        return [
            "No deployable agent evaluated yet (e.g. `nbv evaluate --agent agent5-deployable`): "
            "the headline compares those with the strongest label-free baseline.",
            "",
        ]
    if preset in REDUCED_PRESETS and not beaten_everywhere:
        out += [
            f"At the {preset} preset's scale (few SAC steps, weaker classifiers) this run does "
            "not show a learned policy beating looking around; the standard preset (`nbv sweep "
            "--config standard`) is where that is measured over seeds: docs/RESULTS.md.",
            "",
        ]
    lines = [
        "## Headline: label-free agents against the strongest label-free baseline",
        "",
        *out,
        "Fused accuracy % after k actions (the probabilities of the new views so far, "
        "multiplied: a decision a deployed system can make), every policy on the same start "
        "poses of its mode. The strongest label-free baseline is the one of the evaluation "
        "with the highest fused accuracy after all actions (no label, no simulator look-ahead; "
        "the arm's IK check is allowed, as a real controller has it).",
        "",
        "| mode | agent | strongest label-free baseline | actions k | agent | baseline | agent minus baseline, paired [95 % CI] |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Paired: the start poses resampled together for the agent and the baseline (one "
        "training seed; `nbv report --seeds` gives the spread over training runs); **bold**: "
        "the interval is above zero.",
        "",
    ]
    if strict:  # another baseline is ahead after some k: the stricter comparison beside it
        lines += [
            *strict,
            "(The strongest after each k is picked after looking, so it favours the baselines.)",
            "",
        ]
    return lines + _all_policies(summaries)


def _strongest_at_each_k(s: EvalSummary, ks: list[int]) -> list[tuple[int, str, Any]]:
    """(k, the label-free baseline with the highest fused accuracy after k actions, the
    agent minus it, paired) for each k the evaluation has the paired difference of."""
    label_free = [p for p, h in s.policies.items() if p != "agent" and h.deployable]
    out = []
    for k in ks:
        after = {
            p: acc
            for p in label_free
            if k < len(s.agent_minus_policy_fused_by_k.get(p, []))
            and (acc := s.policies[p].fused_after(k, s.steps)) is not None
        }
        if after:  # a tie: the first in the evaluation's order
            p = max(after, key=lambda p: after[p])
            out.append((k, p, s.agent_minus_policy_fused_by_k[p][k]))
    return out


def _all_policies(summaries: list[EvalSummary]) -> list[str]:
    rows = []
    for s in summaries:
        if s.observation != "deployable":
            continue
        paired = s.agent_minus_policy_fused
        for p, h in s.policies.items():
            registered = find(p)
            if not (h.deployable or (registered is not None and registered.reference)):
                continue
            label = f"{s.agent} (learned)" if p == "agent" else p
            if not h.deployable:
                label += " (uses the simulator)"
            rows.append(
                f"| {s.mode} | {label} | {_pct(h.accuracy_fused)}{_ci(h)} | "
                f"{_diff_cell(paired.get(p))} | {_pct(h.accuracy_most_confident)} | "
                f"{h.new_views_per_episode:.1f} | {_pct(h.refused_actions)} | "
                f"{h.ik_checks_per_episode:.1f} |"
            )
    return [
        "Every label-free policy after all actions (and the fused greedy look-ahead, which "
        "renders candidates it does not take: an upper reference, not deployable).",
        "",
        "| mode | policy | fused accuracy % [95 % CI] | agent minus this policy, paired [95 % CI] | most confident view % | new views / episode | refused actions % | IK checks / episode |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "New views: the start view and each action that reached its pose with the object in "
        "view at least `env.new_view_min_rotation_deg` (or `_position_m`) from every view "
        "fused before; only those are fused. Refused actions: poses the arm could not reach "
        "(the view stays). IK checks: the arm's reachability checks before commanding a pose "
        "(no render, no classifier).",
        "",
    ]


def agent_section(run: Path, s: EvalSummary) -> list[str]:
    """The paper's table for one agent (the paper's own row beside agent 5 in robot mode only)
    and every policy's decisions, with what each policy knows and what it cost."""
    agent = s.agent
    files = RunLayout(run).evaluation(agent)
    m = load_policy_metrics(files.metrics("agent")) if files.metrics("agent").exists() else None
    h_agent = s.policies.get("agent")
    knows = _knows(h_agent) if h_agent else ""
    out = [
        f"### {agent} ({s.mode} mode, classifier {s.classifier}, observation "
        f"`{s.observation}`{': ' + knows if knows else ''}; {s.episodes_per_object} start "
        f"poses per object, {s.steps} actions)",
        "",
    ]
    # the paper evaluated agent 5 (robot mode, M_pre(S_robot), the label in its observation)
    # only: its numbers stand beside that agent
    paper_agent = (
        agent.partition("-")[0] == "agent5"
        and s.mode == "robot"
        and s.observation in ("paper", "paper_code")
    )
    if m:
        ours, cd = m["conf_true"]["mean"], m["cdiff"]["mean"]
        out += [
            "| | start | first pose (change) | best pose (change) | steps to best |",
            "|---|---|---|---|---|",
        ]
        if paper_agent:
            pe = paper.EVAL
            out.append(
                f"| paper, agent 5, true-class confidence | {pe['start']:.2f} | {pe['first']:.2f} (+{pe['first_change']:.2f}) | "
                f"{pe['best']:.2f} (+{pe['best_change']:.2f}) | {pe['steps_to_best']:.2f} |"
            )
        out += [
            f"| ours, true-class confidence | {ours['start']:.2f} | {ours['first']:.2f} ({ours['first_change']:+.2f}) | "
            f"{ours['best']:.2f} ({ours['best_change']:+.2f}) | {ours['steps_to_best']:.2f} |",
            f"| ours, confidence difference | {cd['start']:.2f} | {cd['first']:.2f} ({cd['first_change']:+.2f}) | "
            f"{cd['best']:.2f} ({cd['best_change']:+.2f}) | {cd['steps_to_best']:.2f} |",
            "",
            "Best pose: the view after one of the actions 1..T with the largest C_diff, chosen "
            "with the true label (the start pose is not a candidate, so a change can be "
            "negative; as in the paper a view cut by the image border is a candidate too, and "
            "after a refused action the view is the previous one); steps to best: the mean over objects of the per-object mean action "
            "index of the best pose, as the paper's 4.28 = 77 / 18. "
            + (
                "" if paper_agent else "The paper reports this table for agent 5 (robot mode) only."
            ),
            "",
            f"Best-pose accuracy (pose chosen with the label, an oracle): ours {_pct(m['accuracy_best_pose_oracle'])} %"
            + (f" (paper, agent 5: {paper.ACCURACY_BEST_POSE} %)" if paper_agent else "")
            + f"; a single start view: ours {_pct(m['accuracy_start_view'])} %"
            + (
                f" (paper, single random views: {paper.ACCURACY_SINGLE_VIEW} %)."
                if paper_agent
                else "."
            ),
            "",
        ]
        names = _class_names(run)
        out += [
            "<details><summary>per object (true-class confidence, agent)</summary>",
            "",
            "| object | start | first (change) | best (change) | steps to best |",
            "|---|---|---|---|---|",
        ]
        for k, v in m["conf_true"]["per_object"].items():
            label = html.escape(names[int(k)]) if int(k) < len(names) else k
            out.append(
                f"| {label} | {v['start']:.2f} | {v['first']:.2f} ({v['first_change']:+.2f}) | "
                f"{v['best']:.2f} ({v['best_change']:+.2f}) | {v['steps_to_best']:.2f} |"
            )
        out += ["", "</details>", ""]
    out += [
        f"Decisions after all {s.steps} actions, for every policy on the same start poses, with "
        "what each policy knows and what it cost per episode (renders and classifier calls "
        "include the look-ahead). Only the fused and most-confident columns are decisions a "
        "deployed system could make, and only by a policy marked deployable. New views: the "
        "start view and each action that the arm reached with the object fully in view, turned "
        "or moved far enough from every view fused before (env.new_view_min_rotation_deg, "
        "env.new_view_min_position_m); the label-free decisions use only those. IK checks: "
        "the arm's reachability checks before commanding a pose (no render, no classifier); "
        "the look-ahead's IK solves are counted there too.",
        "",
        "| policy | what it does | what it knows | new views | refused % | IK checks | renders | classifier calls | fused [95 % CI] | most confident view | start view only | best pose by C_diff (oracle) | mean best C_diff |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p, h in s.policies.items():
        out.append(
            f"| {p} | {h.description} | {_knows(h)} | {h.new_views_per_episode:.1f} | "
            f"{_pct(h.refused_actions)} | {h.ik_checks_per_episode:.1f} | "
            f"{h.renders_per_episode:.1f} | "
            f"{h.classifier_calls_per_episode:.1f} | {_pct(h.accuracy_fused)}{_ci(h)} | "
            f"{_pct(h.accuracy_most_confident)} | {_pct(h.accuracy_start_view)} | "
            f"{_pct(h.accuracy_best_pose_oracle)} | {h.cdiff['best']:+.3f} |"
        )
    out.append("")
    if files.figure("accuracy_vs_actions.png").exists():
        out.append(
            f"![{agent}: accuracy after k actions]({files.figure('accuracy_vs_actions.png').relative_to(run)})"
        )
    out += figure_grid(
        run,
        [
            (
                f"{agent}: best pose (label-chosen) {kind}",
                files.figure(f"agent_best_pose_{kind}.png"),
            )
            for kind in ("confusion", "umap")
        ],
        f"{agent}: confusion and UMAP at the best pose",
        per_row=2,
    )
    out += [
        "",
        "Brackets: 95 % bootstrap intervals over the start poses (one training seed; several seeds would also give the spread over training runs).",
        "",
    ]
    return out


def markdown_to_html(md: str, run: Path) -> str:
    """HTML (Python-Markdown, tables extension) with every figure embedded as base64, so the file
    stands alone."""
    import markdown

    body = markdown.markdown(md, extensions=["tables"])

    def embed(m: re.Match[str]) -> str:
        path = run / html.unescape(m.group(1))
        if not path.exists():
            return m.group(0)
        return f'src="data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()}"'

    body = re.sub(r'src="([^"]+\.png)"', embed, body)
    style = (
        "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;font-size:14px}"
        "th{background:#f3f3f3}img{max-width:100%}"
    )
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>nbv report</title><style>{style}</style>"
        f"</head><body>{body}</body></html>\n"
    )


def write_sweep_report(root: Path, runs: list[Path]) -> tuple[Path, Path]:
    """``root/report.md`` and ``root/report.html`` of a sweep: the label-free accuracy of every
    agent and policy over the seeds (mean and 95 % t-interval), each seed's headline, and where
    each seed's own report is."""
    from nbv.run import RunLayout

    out = [
        f"# nbv sweep: {html.escape(str(root))}",
        "",
        f"{len(runs)} run folders, the same study with different seeds; each has its own full "
        "report (`report.html` in its folder).",
        "",
        "## Across seeds",
        "",
        *seed_table(runs),
    ]
    for run in runs:
        summaries = [
            EvalSummary.load(e.summary)
            for e in RunLayout(run).all_evaluations()
            if e.summary.exists()
        ]
        out += [f"## {html.escape(run.name)}", ""]
        lines = headline(summaries)
        out += [line.replace("## Headline", "### Headline", 1) for line in lines]
    md = "\n".join(out) + "\n"
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "report.md", md)
    atomic_write_text(root / "report.html", markdown_to_html(md, root))
    return root / "report.md", root / "report.html"


def write_report(run: Path, seeds: list[Path] | None = None) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` of ``run``. ``seeds``: other run folders of the same
    study with other seeds (intervals over seeds); each must differ from ``run`` only in its
    seed and have an evaluation."""
    from nbv.config import to_dict
    from nbv.run import first_difference, open_run

    layout = RunLayout(run)
    # as each folder's version meant it: a key added since (config.ADDED_KEYS) is no difference
    mine = to_dict(open_run(run)[1])
    for other in seeds or []:
        theirs_layout = RunLayout(other)
        if not theirs_layout.evals.is_dir() or not theirs_layout.config.exists():
            raise DataError(
                f"--seeds: {str(other)!r} has no evaluation (run `nbv evaluate` there first)"
            )
        theirs = to_dict(open_run(other)[1])
        diff = first_difference({**mine, "seed": 0}, {**theirs, "seed": 0})
        if diff:
            raise ConfigError(
                f"--seeds: {str(other)!r} is not the same study with another seed ({diff})"
            )
    from nbv.evaluate.plots import validation_curves

    validation_curves(run)  # every agent's curve in one figure (None without agents)
    md = build_markdown(run, seeds)
    atomic_write_text(layout.report_md, md)
    atomic_write_text(layout.report_html, markdown_to_html(md, run))
    return layout.report_md, layout.report_html
