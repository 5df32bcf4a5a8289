"""docs/RESULTS.md as a reference generated from run folders (``nbv results``): for each study
(run folders that differ only in their seed) what made it (commit, machine, date, whether its
config is the preset as it is now), the classifiers beside the paper's Table I, the agents
against the strongest label-free baseline over the seeds, and the time per seed. Nothing in it
is typed by hand: to change a number, change the runs and run the command again.

What the document reads of a run is small (its config, provenance, classifier accuracies,
stage times and each policy's accuracy curves), so ``nbv results`` also writes it as one
:class:`RunDigest` per run folder, which ``--runs`` takes in the folder's place: a study's
seeds made on different machines, or whose run folders (gigabytes of images and checkpoints)
are gone, still make their document, byte for byte the one their folders made.
"""

from __future__ import annotations

import datetime
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from nbv import paper
from nbv.config import ExperimentConfig, load_config, stored_config, to_dict
from nbv.errors import ConfigError, DataError
from nbv.evaluate.report import SEED_KEYS
from nbv.io import JsonRecord, read_json
from nbv.paper import MODEL_LABELS
from nbv.results import ClassifierAccuracy
from nbv.run import RunLayout, first_difference, open_run, read_times


@dataclass(frozen=True, kw_only=True)
class RunDigest(JsonRecord):
    """What a results document reads of one run folder, as one JSON file of a few tens of kB
    (``nbv results`` writes it; ``--runs`` takes it in the folder's place)."""

    WHAT: ClassVar[str] = "run digest"
    #: this file format's version
    FORMAT: ClassVar[int] = 1

    digest: int
    #: the run folder it was read from, as given to ``nbv results``
    run: str
    #: the run's config.yaml as a nested dict
    config: dict[str, Any]
    #: provenance.json: stage -> what made it (empty: made before provenance.json)
    provenance: dict[str, dict[str, Any]]
    #: model -> test set -> accuracy % (classifiers/accuracy.json; empty: none evaluated)
    classifiers: dict[str, dict[str, float]]
    #: timings.json (stage -> seconds) and wall_time.json (reproduce_jobsN -> seconds)
    timings: dict[str, float]
    wall_time: dict[str, float]
    #: agent -> policy -> accuracy curves, deployable, ... (report.run_evaluations)
    evaluations: dict[str, dict[str, dict[str, Any]]]

    @classmethod
    def check(cls, data: dict[str, Any]) -> bool:
        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        def mapping(v: Any, values: Callable[[Any], bool]) -> bool:
            return isinstance(v, dict) and all(values(x) for x in v.values())

        def policy(m: Any) -> bool:
            return (
                isinstance(m, dict)
                and mapping(m.get("curves"), lambda c: isinstance(c, list) and all(map(number, c)))
                and all(number(m[k]) for k in SEED_KEYS if k in m)
            )

        return (
            data.get("digest") == cls.FORMAT
            and isinstance(data.get("run"), str)
            and isinstance(data.get("config"), dict)
            and mapping(data.get("provenance"), lambda m: isinstance(m, dict))
            and mapping(data.get("classifiers"), lambda sets: mapping(sets, number))
            and mapping(data.get("timings"), number)
            and mapping(data.get("wall_time"), number)
            and mapping(data.get("evaluations"), lambda by_policy: mapping(by_policy, policy))
        )

    @classmethod
    def of_run(cls, run: Path, cfg: ExperimentConfig) -> RunDigest:
        """The digest of the run folder ``run``, whose config is ``cfg``."""
        from nbv.evaluate.report import run_evaluations

        layout = RunLayout(run)
        classifiers = {}
        if layout.accuracy_json.exists():
            rec = ClassifierAccuracy.load(layout.accuracy_json)
            classifiers = {
                m: {s: float(v["accuracy"]) for s, v in sets.items()}
                for m, sets in rec.models.items()
            }
        return cls(
            digest=cls.FORMAT,
            run=str(run),
            config=to_dict(cfg),
            provenance=read_json(layout.provenance, "provenance")
            if layout.provenance.exists()
            else {},
            classifiers=classifiers,
            timings={k: float(v) for k, v in read_times(layout.timings).items()},
            wall_time={k: float(v) for k, v in read_times(layout.wall_time, "wall time").items()},
            evaluations=run_evaluations(run),
        )

    def experiment(self, where: Path | str) -> ExperimentConfig:
        """The run's config, checked as a stored one (complete; keys added since as its
        version meant them): a damaged one is a one-line error naming ``where``."""
        advice = "write it again with `nbv results` from its run folder"
        name = f"run digest {str(where)!r}"
        try:
            return stored_config(self.config, f"{name}: its config", advice)
        except ConfigError as exc:
            said = str(exc)
            if not said.startswith(name):  # a value out of range: from_dict's own words
                said = f"{name}: its config is not valid ({said}); {advice}"
            raise DataError(said) from None

    def save(self, path: Path) -> None:
        """The digest as ``path`` (atomically), unless ``path`` holds another run's."""
        if path.exists():
            other = RunDigest.load(path, "delete it or write this document elsewhere").run
            if other != self.run:
                raise ConfigError(
                    f"run digest {str(path)!r} holds run {other!r}, not {self.run!r} (their "
                    "names are the same file name); give one of the run folders another path"
                )
        self.to_json(path)


def read_run(path: Path) -> tuple[RunDigest, ExperimentConfig]:
    """``--runs``' one entry: a run folder (read into its digest) or a digest file, and the
    run's config (read once; a digest's that is not valid names the digest file)."""
    if path.is_dir() and RunLayout(path).config.exists():
        cfg = open_run(path)[1]
        return RunDigest.of_run(path, cfg), cfg
    if path.is_file() and path.suffix == ".json":
        d = RunDigest.load(path, "write it again with `nbv results` from its run folder")
        return d, d.experiment(path)
    raise ConfigError(
        f"--runs: {str(path)!r} is neither an nbv run folder (with a config.yaml) nor a run "
        "digest (a .json file `nbv results` wrote)"
    )


def digest_name(run: str) -> str:
    """The file name of a run folder's digest: its path as given, made one file name."""
    return f"{_slug(run.strip('/'))}.json"


#: a study's runs: each run's digest and config
_Study = list[tuple[RunDigest, ExperimentConfig]]


def _study_key(cfg: ExperimentConfig) -> str:
    return json.dumps({**to_dict(cfg), "seed": 0}, sort_keys=True, default=str)


def studies(runs: _Study) -> list[_Study]:
    """``runs`` (each run's digest and config) grouped into studies (the same config but for
    the seed), in the order given."""
    groups: dict[str, _Study] = {}
    for d, cfg in runs:
        group = groups.setdefault(_study_key(cfg), [])
        twice = [o.run for o, c in group if c.seed == cfg.seed]
        if twice:
            raise ConfigError(
                f"--runs: {d.run!r} and {twice[0]!r} are the same study with the same seed "
                f"({cfg.seed}; a run folder and its digest, or a rerun): give one, or the "
                "intervals over seeds would count it twice"
            )
        group.append((d, cfg))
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


def _short(folder: str) -> str:
    """A run folder's last two names (``standard-sweep/seed-2``)."""
    return "/".join(Path(folder).parts[-2:])


def _made_by(d: RunDigest) -> tuple[str, str, str]:
    """(commits, machines, dates) of a run's stages from its ``provenance.json``; a stage
    taken from another run folder (``--reuse``) is named with that folder."""
    made = d.provenance
    if not made:
        return "not recorded (made before provenance.json)", "-", "-"
    commits = sorted(
        {
            (
                "not recorded"
                if "commit" not in m
                else f"{(m['commit'] or 'no git')[:10]}{' (modified)' if m.get('dirty') else ''}"
            )
            + (
                f" (reused from `{_short(m['reused_from'])}`)"
                if isinstance(m.get("reused_from"), str)
                else ""
            )
            for m in made.values()
        }
    )
    machines = sorted(
        {
            f"{m.get('processor')}, {m.get('cpu_cores')} cores"
            + (f", {m['cuda']}" if m.get("cuda") else "")
            for m in made.values()
            if "processor" in m  # a reused part made before provenance.json has none
        }
    ) or ["-"]
    dates = sorted(str(m["date"])[:10] for m in made.values() if "date" in m) or ["-"]
    when = dates[0] if dates[0] == dates[-1] else f"{dates[0]} .. {dates[-1]}"
    return ", ".join(commits), "; ".join(machines), when


def _classifiers(group: _Study) -> list[str]:
    records = [d.classifiers for d, _ in group if d.classifiers]
    if not records:
        return ["No classifier evaluated in these runs.", ""]
    seeds = [c.seed for d, c in group if d.classifiers]
    rows = []
    for model, label in MODEL_LABELS.items():
        for test_set in ("objects", "robot"):
            values = [rec[model][test_set] for rec in records if test_set in rec.get(model, {})]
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


def _times(group: _Study) -> list[str]:
    rows = []
    for d, cfg in group:
        wall = ", ".join(
            f"{float(v) / 60:.1f} min with --jobs {k.removeprefix('reproduce_jobs')}"
            for k, v in d.wall_time.items()
        )
        total = sum(float(v) for v in d.timings.values())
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


def _figure(group: _Study, path: Path, title: str) -> bool:
    """The study's deployable agents and their label-free baselines after k actions, over the
    seeds, as a figure at ``path``; False (nothing written) if no run has an evaluation."""
    from nbv.evaluate.plots import seed_accuracy_curves
    from nbv.evaluate.report import seed_curves_of

    curves = {a: c for a, c in seed_curves_of([d.evaluations for d, _ in group]).items() if c}
    if not curves:
        return False
    seed_accuracy_curves(curves, path, title)
    return True


def _title(group: _Study) -> str:
    """A study's title: its preset (as it was, where it differs from the preset now) and seeds."""
    cfg = group[0][1]
    seeds = ("seeds " if len(group) > 1 else "seed ") + ", ".join(str(c.seed) for _, c in group)
    unlike = _unlike_now(cfg)  # a study is one config but its seed: the first run says it
    return f"The {cfg.name} preset" + (f" as it was ({unlike})" if unlike else "") + f", {seeds}"


def study_section(group: _Study, figure: str | None = None) -> list[str]:
    """One study's section; with ``figure`` (the link from the document to the study's figure,
    :func:`_figure`) that figure too."""
    from nbv.evaluate.report import seed_table_of

    title = _title(group)
    lines = [
        f"## {title}",
        "",
        "| seed | run folder | the preset as it is now | made by nbv at commit | machine | date |",
        "|---|---|---|---|---|---|",
    ]
    for d, c in group:
        commit, machine, date = _made_by(d)
        lines.append(f"| {c.seed} | `{d.run}` | {_as_now(c)} | {commit} | {machine} | {date} |")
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
    lines += seed_table_of([d.evaluations for d, _ in group])
    lines += ["### Time", "", *_times(group)]
    return lines


def results_markdown(
    runs: list[Path],
    command: str,
    figures: Path | None = None,
    prefix: str = "study",
    digests: Path | None = None,
) -> str:
    """The document: a header naming the command that made it, then one section per study.
    ``runs``: run folders or their digests (:func:`read_run`). ``figures``: a folder beside the
    document for each study's figure (``<prefix>-<i>-<preset>.png``, linked as
    ``<folder name>/<file>``; the prefix names the document, so documents sharing the folder
    keep their own); the figures of this prefix that no study has now are removed.
    ``digests``: a folder where each run folder's :class:`RunDigest` is written
    (:func:`digest_name`), to make the document again where the folder is not."""
    read = [read_run(r) for r in runs]
    grouped = studies(read)  # refuses a seed given twice before anything is written
    if digests is not None:
        made = [d for path, (d, _) in zip(runs, read, strict=True) if path.is_dir()]
        names: dict[str, str] = {}
        for d in made:
            name = digest_name(d.run)
            if names.setdefault(name, d.run) != d.run:
                raise ConfigError(
                    f"--runs: {names[name]!r} and {d.run!r} would have the same digest "
                    f"{name!r}; give one of the run folders another path"
                )
        for d in made:
            d.save(digests / digest_name(d.run))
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
    if any(not r.is_dir() for r in runs):
        lines += [
            "Runs given as digests (`.json`) were read from them, not from their folders: a "
            "digest is what `nbv results` read of a run folder, written beside the document "
            "(`results/digests/`), and it makes the same sections as the folder.",
            "",
        ]
    linked = set()  # the figures this document shows
    for i, group in enumerate(grouped, start=1):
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
