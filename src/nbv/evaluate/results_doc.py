"""docs/RESULTS.md as a reference generated from run folders (``nbv results``): for each study
(run folders that differ only in their seed) what made it (commit, machine, date, whether its
config is the preset as it is now), the classifiers beside the paper's Table I, the agents
against the strongest label-free baseline over the seeds, and the time per seed. Nothing in it
is typed by hand: to change a number, change the runs and run the command again.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Any

import numpy as np

from nbv import paper
from nbv.config import ExperimentConfig, load_config, to_dict
from nbv.errors import ConfigError
from nbv.io import read_json
from nbv.paper import MODEL_LABELS
from nbv.results import ClassifierAccuracy
from nbv.run import RunLayout, first_difference, open_run


def _study_key(cfg: ExperimentConfig) -> str:
    import json

    return json.dumps({**to_dict(cfg), "seed": 0}, sort_keys=True, default=str)


def studies(runs: list[Path]) -> list[list[tuple[Path, ExperimentConfig]]]:
    """``runs`` grouped into studies (the same config but for the seed), in the order given."""
    groups: dict[str, list[tuple[Path, ExperimentConfig]]] = {}
    for run in runs:
        if not RunLayout(run).config.exists():
            raise ConfigError(f"--runs: {str(run)!r} is not an nbv run folder (no config.yaml)")
        cfg = open_run(run)[1]
        groups.setdefault(_study_key(cfg), []).append((run, cfg))
    return list(groups.values())


def _unlike_now(cfg: ExperimentConfig) -> str | None:
    """How ``cfg`` differs from its preset as the code has it now (with its seed): None if not."""
    try:
        now = load_config(cfg.name, [f"seed={cfg.seed}"])
    except ConfigError:
        return f"no preset {cfg.name!r} now"
    diff = first_difference(to_dict(cfg), to_dict(now))
    return None if diff is None else diff.replace(", given ", ", the preset now ")


def _as_now(cfg: ExperimentConfig) -> str:
    """Whether ``cfg`` is its preset as the code has it now (with its seed)."""
    diff = _unlike_now(cfg)
    return "yes" if diff is None else f"no ({diff})"


def _made_by(run: Path) -> tuple[str, str, str]:
    """(commits, machines, dates) of a run's stages from ``provenance.json``."""
    path = RunLayout(run).provenance
    if not path.exists():
        return "not recorded (made before provenance.json)", "-", "-"
    made: dict[str, dict[str, Any]] = read_json(path, "provenance")
    commits = sorted(
        {
            f"{(m.get('commit') or 'no git')[:10]}{' (modified)' if m.get('dirty') else ''}"
            for m in made.values()
        }
    )
    machines = sorted(
        {
            f"{m.get('processor')}, {m.get('cpu_cores')} cores"
            + (f", {m['cuda']}" if m.get("cuda") else "")
            for m in made.values()
        }
    )
    dates = sorted(str(m.get("date", "?"))[:10] for m in made.values())
    when = dates[0] if dates[0] == dates[-1] else f"{dates[0]} .. {dates[-1]}"
    return ", ".join(commits), "; ".join(machines), when


def _classifiers(group: list[tuple[Path, ExperimentConfig]]) -> list[str]:
    records = [
        ClassifierAccuracy.load(RunLayout(r).accuracy_json)
        for r, _ in group
        if RunLayout(r).accuracy_json.exists()
    ]
    if not records:
        return ["No classifier evaluated in these runs.", ""]
    seeds = [c.seed for r, c in group if RunLayout(r).accuracy_json.exists()]
    rows = []
    for model, label in MODEL_LABELS.items():
        for test_set in ("objects", "robot"):
            values = [
                rec.models[model][test_set]["accuracy"]
                for rec in records
                if test_set in rec.models.get(model, {})
            ]
            if len(values) != len(records):
                continue
            rows.append(
                f"| {label} | S_{test_set} | "
                + " | ".join(f"{v:.1f}" for v in values)
                + f" | {np.mean(values):.1f} | {paper.ACCURACY[model][test_set]:.2f} |"
            )
    head = " | ".join(f"seed {s}" for s in seeds)
    return [
        "Test accuracy % of the classifiers (paper Table I), per seed, the mean and the paper's.",
        "",
        f"| model | test set | {head} | mean | paper |",
        f"|---|---|{'---|' * len(seeds)}---|---|",
        *rows,
        "",
    ]


def _times(group: list[tuple[Path, ExperimentConfig]]) -> list[str]:
    rows = []
    for run, cfg in group:
        layout = RunLayout(run)
        stages = read_json(layout.timings, "stage timings") if layout.timings.exists() else {}
        walls = read_json(layout.wall_time, "wall time") if layout.wall_time.exists() else {}
        wall = ", ".join(
            f"{float(v) / 60:.1f} min with --jobs {k.removeprefix('reproduce_jobs')}"
            for k, v in walls.items()
        )
        total = sum(float(v) for v in stages.values())
        rows.append(f"| {cfg.seed} | {total / 60:.1f} | {wall or '-'} |")
    return [
        "Time per seed: the stages' wall times summed (min; what one job would take), and "
        "`nbv reproduce`'s own wall time (stages at once with --jobs; summed over resumed "
        "calls).",
        "",
        "| seed | stages summed (min) | nbv reproduce |",
        "|---|---|---|",
        *rows,
        "",
    ]


def _slug(name: str) -> str:
    """A preset's name as a file name (a config's ``name`` is free text)."""
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "study"


def _figure(group: list[tuple[Path, ExperimentConfig]], path: Path, title: str) -> bool:
    """The study's deployable agents and their label-free baselines after k actions, over the
    seeds, as a figure at ``path``; False (nothing written) if no run has an evaluation."""
    from nbv.evaluate.plots import seed_accuracy_curves
    from nbv.evaluate.report import seed_curves

    curves = {a: c for a, c in seed_curves([r for r, _ in group]).items() if c}
    if not curves:
        return False
    seed_accuracy_curves(curves, path, title)
    return True


def _title(group: list[tuple[Path, ExperimentConfig]]) -> str:
    """A study's title: its preset (as it was, where it differs from the preset now) and seeds."""
    cfg = group[0][1]
    seeds = ("seeds " if len(group) > 1 else "seed ") + ", ".join(str(c.seed) for _, c in group)
    unlike = _unlike_now(cfg)  # a study is one config but its seed: the first run says it
    return f"The {cfg.name} preset" + (f" as it was ({unlike})" if unlike else "") + f", {seeds}"


def study_section(
    group: list[tuple[Path, ExperimentConfig]], figure: str | None = None
) -> list[str]:
    """One study's section; with ``figure`` (the link from the document to the study's figure,
    :func:`_figure`) that figure too."""
    from nbv.evaluate.report import seed_table

    title = _title(group)
    lines = [
        f"## {title}",
        "",
        "| seed | run folder | the preset as it is now | made by nbv at commit | machine | date |",
        "|---|---|---|---|---|---|",
    ]
    for run, c in group:
        commit, machine, date = _made_by(run)
        lines.append(f"| {c.seed} | `{run}` | {_as_now(c)} | {commit} | {machine} | {date} |")
    lines += ["", "### Classifiers", "", *_classifiers(group)]
    lines += ["### Agents and baselines (robot and objects mode, label-free decisions)", ""]
    if figure:
        lines += [
            f"![{title}: each deployable agent and its label-free baselines, fused accuracy "
            f"after k actions]({figure})",
            "",
            "The figure: each policy's mean over the seeds; shaded, the agent's 95 % "
            "t-interval over the seeds (none with one seed; drawn within 0-100 %).",
            "",
        ]
    lines += seed_table([r for r, _ in group])
    lines += ["### Time", "", *_times(group)]
    return lines


def results_markdown(
    runs: list[Path], command: str, figures: Path | None = None, prefix: str = "study"
) -> str:
    """The document: a header naming the command that made it, then one section per study.
    ``figures``: a folder beside the document for each study's figure
    (``<prefix>-<i>-<preset>.png``, linked as ``<folder name>/<file>``; the prefix names the
    document, so documents sharing the folder keep their own); the figures of this prefix that
    no study has now are removed."""
    today = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    lines = [
        "# Results",
        "",
        f"Generated on {today} by `{command}` from the run folders each section names; do not "
        "edit it by hand: change the runs and run the command again. Each section is one "
        "study (run folders that differ only in their seed), with what made it. The paper's "
        "numbers stand beside ours where the paper has them. Each run's own report "
        "(`<run>/report.md`) says how every number is computed and has the paper's tables; the "
        "history of the project's numbers is in CHANGELOG.md and git.",
        "",
    ]
    linked = set()  # the figures this document shows
    for i, group in enumerate(studies(runs), start=1):
        link = None
        if figures is not None:
            name = f"{prefix}-{i}-{_slug(group[0][1].name)}.png"
            title = f"{_title(group)}: fused accuracy after k actions"
            if _figure(group, figures / name, title):
                link = f"{figures.name}/{name}"
                linked.add(name)
        lines += study_section(group, link)
    if figures is not None and figures.is_dir():
        for stale in figures.glob(f"{prefix}-*.png"):
            if stale.name not in linked:
                stale.unlink()
    return "\n".join(lines).rstrip() + "\n"
