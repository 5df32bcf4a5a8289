"""Figures only (matplotlib, Agg backend): no metrics are computed here."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nbv.io import atomic_save_with


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:  # type: ignore[no-untyped-def]
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_with(path, lambda p: fig.savefig(p, dpi=120, format="png", bbox_inches="tight"))
    _plt().close(fig)


def _short(name: str) -> str:
    return name.replace("Object_", "O").replace("Distractor_", "D")


def confusion(cm: np.ndarray, names: Sequence[str], path: Path, title: str) -> None:
    """Row-normalised confusion matrix (rows: true class)."""
    plt = _plt()
    n = len(names)
    fig, ax = plt.subplots(figsize=(max(4, 0.35 * n + 2), max(3.5, 0.35 * n + 1.5)))
    im = ax.imshow(cm, vmin=0, vmax=1, cmap="Blues")
    ticks = [_short(s) for s in names]
    ax.set_xticks(range(n), ticks, rotation=90, fontsize=7)
    ax.set_yticks(range(n), ticks, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    _save(fig, path)


def umap_embedding(
    probs: np.ndarray,
    labels: np.ndarray,
    names: Sequence[str],
    path: Path,
    title: str,
    seed: int = 0,
) -> None:
    """2-D UMAP of softmax outputs, coloured by true class (as the paper's figures)."""
    import warnings

    plt = _plt()
    n = len(probs)
    if n < 5:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import umap

        reducer = umap.UMAP(
            n_neighbors=min(15, n - 1),
            random_state=seed,
            n_jobs=1,
            init="random" if n < 30 else "spectral",
        )
        xy = reducer.fit_transform(probs)
    fig, ax = plt.subplots(figsize=(6, 5))
    for k, name in enumerate(names):
        sel = labels == k
        if np.any(sel):
            colour, marker = class_style(k)
            ax.scatter(xy[sel, 0], xy[sel, 1], s=9, color=colour, marker=marker, label=_short(name))
    ax.legend(fontsize=6, markerscale=2, ncol=2, loc="best")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    _save(fig, path)


#: ten colours (tab10) times three markers: 18 classes (and up to 30) told apart in a scatter;
#: tab20's light and dark pairs of one hue were not
_MARKERS = ("o", "^", "s")


def class_style(k: int) -> tuple[Any, str]:
    """The colour and marker of class ``k`` in scatter plots."""
    import matplotlib

    return matplotlib.colormaps["tab10"](k % 10), _MARKERS[(k // 10) % len(_MARKERS)]


def _check_validation(files: Any) -> None:
    """A finished agent's validation.csv must be the one its training.json recorded (a file cut
    short was drawn as a shorter curve)."""
    from nbv.errors import DataError
    from nbv.io import file_sha256
    from nbv.results import TrainingSummary

    if not files.training.exists():
        return
    recorded = TrainingSummary.load(files.training).validation_sha256
    if recorded is not None and file_sha256(files.validation) != recorded:
        raise DataError(
            f"{str(files.validation)!r} does not match the SHA-256 in training.json (damaged); "
            f"restore it, or delete {str(files.dir)!r} and run `nbv agent train --agent "
            f"{files.dir.name} --run {files.dir.parent.parent}` to train the agent again"
        )


def validation_curves(run: Path) -> Path | None:
    """Validation mean confidence difference vs training steps for every agent of a run (as the
    paper's figure), shaded one standard error over the validation objects, with each agent's
    random-views level on the same starts (dashed) and zero; written to ``agents/validation.png``."""
    import csv

    from nbv.io import read_json
    from nbv.results import SELECTION_COLUMN
    from nbv.run import RunLayout

    layout = RunLayout(run)
    agents = [a for a in layout.all_agents() if a.validation.exists()]
    if not agents:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.axhline(0.0, color="0.4", lw=0.8)
    references = 0
    metrics = set()
    for files in agents:
        _check_validation(files)
        with files.validation.open() as fh:
            rows = list(csv.DictReader(fh))
        # each agent's curve is the number that picks its best model (agent.select_by)
        metric = _selection_metric(files.config)
        if rows and SELECTION_COLUMN[metric] not in rows[0]:  # an older validation.csv
            metric = "cdiff"
        column = SELECTION_COLUMN[metric]
        prefix = f"{metric}_"  # its per-object columns
        metrics.add(metric)
        steps = [int(r["step"]) for r in rows]
        mean = np.array([float(r[column]) for r in rows])
        per_object = np.array(
            [[float(v) for k, v in r.items() if k.startswith(prefix)] for r in rows]
        )
        label = files.dir.name + ("" if metric == "cdiff" else f" ({metric})")
        (line,) = ax.plot(steps, mean, marker="o", ms=3, label=label)
        if per_object.shape[1] > 1:
            se = per_object.std(axis=1, ddof=1) / np.sqrt(per_object.shape[1])
            ax.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.15, lw=0)
        if files.validation_random.exists():
            random_row = read_json(files.validation_random, "random validation")
            if column in random_row:
                ax.axhline(float(random_row[column]), color=line.get_color(), ls="--", lw=1)
                references += 1
    if references:
        ax.plot([], [], color="0.3", ls="--", lw=1, label="blind random views (same starts)")
    ax.set_xlabel("training steps")
    labels = {"cdiff": "validation mean C_diff", "fused_cdiff": "validation fused C_diff"}
    # one kind of curve: its name; both (agents picked differently): the legend says which
    ax.set_ylabel(labels[next(iter(metrics))] if len(metrics) == 1 else "validation C_diff")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path = layout.validation_figure
    _save(fig, path)
    return path


def _selection_metric(agent_config: Path) -> str:
    """``agent.select_by`` of an agent, from its saved config (``cdiff`` where there is none)."""
    from nbv.config import load_stored, selection_metric

    if not agent_config.is_file():  # an agent of an older nbv: picked by the per-view C_diff
        return "cdiff"
    return selection_metric(load_stored(agent_config))


_POLICY_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">", "h", "p")
_POLICY_LINES = ("-", "--", "-.", ":")


def policy_styles(policies: list[str]) -> dict[str, dict[str, Any]]:
    """A look per policy that stays apart when curves tie: its own colour, marker and line
    style, and a small sideways offset (at most +-0.2 of an action), the agent drawn first and
    thicker."""
    n = len(policies)
    colours = [f"C{i % 10}" for i in range(n)]
    return {
        p: {
            "color": colours[i],
            "marker": _POLICY_MARKERS[i % len(_POLICY_MARKERS)],
            "ls": _POLICY_LINES[i % len(_POLICY_LINES)],
            "lw": 2.2 if p == "agent" else 1.2,
            "offset": 0.0 if n == 1 else 0.4 * (i / (n - 1) - 0.5),
        }
        for i, p in enumerate(policies)
    }


def accuracy_vs_actions(
    curves: dict[str, dict[str, list[float]]],
    path: Path,
    title: str,
    cis: dict[str, dict[str, list[list[float]]]] | None = None,
) -> None:
    """Accuracy after k actions for every policy, one panel per decision rule (two label-free, one
    oracle); shaded: 95 % bootstrap intervals over episodes (the agent's only, so the panel
    stays readable). The label-free rules use the new views among the k actions (a refused or
    cut-off view adds nothing). Tied policies stay apart (:func:`policy_styles`); one legend
    below the panels."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.4), sharey=True)
    styles = {
        "fused": "fused probabilities (label-free)",
        "most_confident": "most confident view (label-free)",
        "oracle_best": "best pose by C_diff (oracle: uses the label)",
    }
    looks = policy_styles(list(curves))
    handles: list[Any] = []
    for ax, (rule, label) in zip(axes, styles.items(), strict=True):
        handles = []
        for policy, c in curves.items():
            look = looks[policy]
            x = np.arange(len(c[rule])) + look["offset"]
            (line,) = ax.plot(
                x,
                [100 * v for v in c[rule]],
                color=look["color"],
                marker=look["marker"],
                ls=look["ls"],
                lw=look["lw"],
                ms=4,
                label=policy,
            )
            handles.append(line)
            ci = (cis or {}).get(policy, {}).get(rule)
            if ci and policy == "agent":
                lo, hi = np.array(ci, dtype=float).T
                ax.fill_between(x, 100 * lo, 100 * hi, color=look["color"], alpha=0.15)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("actions after the start view (k)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    fig.legend(
        handles,
        [h.get_label() for h in handles],
        loc="lower center",
        ncol=min(len(handles), 6),
        fontsize=8,
        frameon=False,
    )
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(bottom=0.28, top=0.86, wspace=0.08)
    _save(fig, path)


def seed_accuracy_curves(
    curves: dict[str, dict[str, tuple[list[float], list[float] | None, list[float] | None, int]]],
    path: Path,
    title: str,
) -> None:
    """One panel per deployable agent: its fused accuracy after k actions and its label-free
    baselines', each the mean over the runs (seeds); shaded: the agent's 95 % t-interval over
    the runs (:func:`nbv.evaluate.report.seed_curves`), none with one run, drawn within 0-100 %."""
    plt = _plt()
    agents = list(curves)
    fig, axes = plt.subplots(1, len(agents), figsize=(5.2 * len(agents), 4.2), squeeze=False)
    for ax, agent in zip(axes[0], agents, strict=True):
        looks = policy_styles(list(curves[agent]))
        runs = 0
        for policy, (mean, lo, hi, n) in curves[agent].items():
            runs = max(runs, n)
            look = looks[policy]
            x = np.arange(len(mean)) + look["offset"]
            ax.plot(
                x,
                [100 * v for v in mean],
                color=look["color"],
                marker=look["marker"],
                ls=look["ls"],
                lw=look["lw"],
                ms=4,
                label=agent if policy == "agent" else policy,
            )
            if policy == "agent" and lo is not None and hi is not None:
                band = np.arange(len(lo)) + look["offset"]  # drawn within 0-100 %
                low, high = (100 * np.clip(np.asarray(v, dtype=float), 0, 1) for v in (lo, hi))
                ax.fill_between(band, low, high, color=look["color"], alpha=0.15)
        ax.set_title(f"{agent} ({runs} seed{'s' if runs > 1 else ''})", fontsize=9)
        ax.set_ylim(top=101)
        ax.set_xlabel("actions after the start view (k)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0][0].set_ylabel("fused accuracy (%), label-free")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
