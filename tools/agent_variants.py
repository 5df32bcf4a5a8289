"""Dev tool: what the refusal handling, the step features and the reward do to a deployable
robot-mode agent (issue 15), each variant trained and evaluated the same way.

Every variant is its own run folder under --root, made from --preset with the variant's
``--set`` overrides on top, with the classifiers of --source copied in (so all variants see the
same M_pre(S_robot) and only the agent differs). In each it trains ``agent5-deployable`` (robot
mode, M_pre(S_robot), 10 steps per episode, the label-free observation) from scratch, that is
without agent 4's weights, for --steps steps, and evaluates it beside random views and the
fixed sweep on the run's saved start poses (``nbv evaluate``; the paired interval is the
agent minus each baseline over the same start poses). One variant, ``paper_obs+fused_reward``,
trains ``agent5`` instead (the paper's observation, which holds the true class's C_diff).
``--baselines`` evaluates greedy look-ahead and the oracle (no agent) in ``--root/baselines``
on the same starts.

  OMP_NUM_THREADS=1 .venv/bin/python tools/agent_variants.py --source runs/standard \\
      --root runs/variants --steps 20000

Since issue 28 ``random`` and ``sweep`` check each pose with the arm's IK before commanding it
(the blind ones, which the tables of issue 15 were made with, are ``random_blind`` and
``sweep_blind``), and a new view is 15 degrees or 0.2 m from every fused view: a root made
before compares with the blind ones, a new root with the checked ones (the env's
``new_view_min_*`` keys in each variant's config.yaml say which).

Issue 30's search (one root per seed; the label-free baselines once per seed in its
``baselines`` folder; then search.md: the variants by validation fused C_diff, and the agent
minus each seed's strongest label-free baseline):

  OMP_NUM_THREADS=1 .venv/bin/python tools/agent_variants.py --source runs/q0 --preset quick \
      --root runs/i30q/s100 --steps 8000 --episodes 5 --seed 100 \
      --variants preset gain gain+belief gain+belief+memory gain+belief+memory+closest \
      gain+belief+memory+delta --baselines --baseline-policies random sweep fixed_tour
  .venv/bin/python tools/agent_variants.py --source runs/q0 --root runs/i30q \
      --figure runs/i30q/s100 runs/i30q/s101 runs/i30q/s102

With ``--init-from-source`` each variant's agent starts where the preset starts it
(agent5-deployable from agent4-deployable, copied from --source, which must have trained it:
``nbv agent train --agent agent4 --observation deployable --run <source>``), as the headline
runs do; the tables in docs/SEARCH.md so far were made without it (from scratch).

Resumable: a variant whose training or evaluation is done is not redone (the stages resume).
Writes results.json and results.md under --root.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

#: what the variants measured before the standard preset switched to env.reward=fused_gain and
#: agent.select_by existed had (the paper's reward; every agent picked by the per-view C_diff):
#: set, so that they mean the same today
PAPER_REWARD = "env.reward=cdiff"
BY_CDIFF = "agent.select_by=cdiff"

#: the fused reward, the fused belief in the observation and the step features (a refused
#: step shows; the time left)
GAIN_BELIEF = ["env.reward=fused_gain", "env.fuse_probabilities=true", "env.step_features=true"]

#: name -> the --set overrides it adds to the preset
VARIANTS: dict[str, list[str]] = {
    "paper": [PAPER_REWARD],  # the paper's deployable agent: refuse, no step features, C_diff
    "features": ["env.step_features=true", PAPER_REWARD],
    "closest": ["env.unreachable=closest", PAPER_REWARD],
    "fused": ["env.reward=fused_gain", "env.fuse_probabilities=true", BY_CDIFF],
    "fused_obs": ["env.fuse_probabilities=true", PAPER_REWARD],  # the fused observation alone
    "fused_reward": ["env.reward=fused_gain", BY_CDIFF],  # the fused reward alone
    "features+fused": [
        "env.step_features=true",
        "env.reward=fused_gain",
        "env.fuse_probabilities=true",
        BY_CDIFF,
    ],
    # agent5 with the paper's observation (pose + the true class's C_diff: uses the label), the
    # fused reward as fused_reward: what the label in the observation adds
    "paper_obs+fused_reward": ["env.reward=fused_gain", BY_CDIFF],
    # fused_reward with the model picked by the fused decision's validation C_diff (the default
    # agent.select_by=auto with this reward)
    "fused_reward+fused_select": ["env.reward=fused_gain", "agent.select_by=fused_cdiff"],
    # fused_reward trained with agent.overlap (the env in a worker while the update runs)
    "fused_reward+overlap": ["env.reward=fused_gain", BY_CDIFF, "agent.overlap=true"],
    # issue 30's search: each on the preset as it is (agent.select_by auto: the fused
    # decision's validation C_diff with fused_gain), one thing added at a time
    "preset": [],
    "gain": ["env.reward=fused_gain"],
    "gain+belief": [*GAIN_BELIEF],
    "gain+belief+memory": [*GAIN_BELIEF, "env.view_memory=true"],
    "gain+belief+memory+closest": [*GAIN_BELIEF, "env.view_memory=true", "env.unreachable=closest"],
    "gain+belief+memory+delta": [*GAIN_BELIEF, "env.view_memory=true", "env.action_mode=delta"],
    # the preset's env commanding only reachable poses: an unreachable one is replaced by the
    # IK's closest reachable pose (the standard preset's search; at the quick preset the rule
    # was tried on top of the quick search's env, gain+belief+memory+closest)
    "preset+closest": ["env.unreachable=closest"],
    # the preset's agent5 starting from agent4's learnt entropy coefficient, not from 1.0
    "preset+keep_ent_coef": ["agent.init_ent_coef=keep"],
    # the preset's env with the sample-efficient variants of SAC (agent.algorithm)
    "tqc": ["agent.algorithm=tqc"],
    "crossq": ["agent.algorithm=crossq"],
}

AGENT = "agent5-deployable"
#: the variants whose agent is not AGENT
AGENTS = {"paper_obs+fused_reward": "agent5"}
#: a run folder per seed that evaluates the baselines that look ahead (no agent): greedy and
#: oracle, on the same starts as every variant (the starts depend on the seed and scene only)
BASELINES = "baselines"
BASELINE_POLICIES = ("random", "sweep", "greedy", "oracle")


def run_variant(
    name: str,
    source: Path,
    root: Path,
    preset: str,
    steps: int,
    seed: int,
    episodes: int,
    init_from_source: bool = False,
) -> dict[str, object]:
    """One variant's run folder under ``root``: its agent trained (from scratch, or with
    ``init_from_source`` from the agent the preset starts it from, as --source trained it)
    and evaluated."""
    from nbv.agent.sac import train
    from nbv.config import with_overrides
    from nbv.results import EvalSummary, TrainingSummary
    from nbv.run import RunLayout, open_run
    from nbv.stages.agents import agent_config
    from nbv.stages.evaluation import evaluate_agent

    sets = [
        *VARIANTS[name],
        f"seed={seed}",
        f"agent.total_steps={steps}",
        "agent.finetune_steps=0",  # --steps is every variant's budget, agent5's too
        f"eval.episodes_per_object={episodes}",
        "eval.policies=[agent, random, sweep]",
    ]
    run, cfg = open_run(root / name, preset if not (root / name).exists() else None, sets)
    layout = RunLayout(run)
    if not layout.classifiers.exists():
        shutil.copytree(RunLayout(source).classifiers, layout.classifiers)
    agent, acfg = agent_config(cfg, AGENTS.get(name, AGENT))
    if init_from_source and acfg.agent.init_from:  # as the preset: agent5 from agent4
        start = layout.agent(acfg.agent.init_from)
        if not start.best.exists():
            given = RunLayout(source).agent(acfg.agent.init_from)
            if not given.best.exists():
                raise SystemExit(
                    f"--init-from-source: {given.best} does not exist; train it first "
                    f"(nbv agent train --run {source} ...)"
                )
            start.dir.mkdir(parents=True, exist_ok=True)
            shutil.copy2(given.best, start.best)
    else:
        acfg = with_overrides(acfg, "agent.init_from=")  # from scratch: every variant alike
    files = layout.agent(agent)
    t0 = time.perf_counter()
    training = (
        TrainingSummary.load(files.training) if files.training.exists() else train(acfg, run, agent)
    )
    summary = (
        EvalSummary.load(layout.evaluation(agent).summary)
        if layout.evaluation(agent).summary.exists()
        else evaluate_agent(cfg, run, agent)
    )
    return {
        "variant": name,
        "sets": VARIANTS[name],
        "steps": training.steps,
        "steps_per_second": training.steps_per_second_this_call,
        "best_validation": training.best_validation_mean_cdiff,
        "final_validation": training.final_validation_mean_cdiff,
        "policies": {
            p: {
                "fused": h.accuracy_fused,
                "ci95": h.accuracy_fused_ci95,
                "most_confident": h.accuracy_most_confident,
                "new_views": h.new_views_per_episode,
                "refused": h.refused_actions,
            }
            for p, h in summary.policies.items()
        },
        "agent_minus": summary.agent_minus_policy_fused,
        "seconds_this_call": round(time.perf_counter() - t0, 1),
    }


def run_baselines(
    source: Path,
    root: Path,
    preset: str,
    seed: int,
    episodes: int,
    policies: tuple[str, ...] = BASELINE_POLICIES,
) -> None:
    """greedy and oracle (with random and the sweep, as a check that the starts are the same)
    in a run folder of their own, under AGENT's evaluation folder; nothing is trained."""
    from nbv.run import RunLayout, open_run
    from nbv.stages.evaluation import evaluate_agent

    sets = [
        PAPER_REWARD,  # what the first ones were made with; no baseline's choice depends on it
        f"seed={seed}",
        f"eval.episodes_per_object={episodes}",
        f"eval.policies=[{', '.join(policies)}]",
    ]
    folder = root / BASELINES
    run, cfg = open_run(folder, preset if not folder.exists() else None, sets)
    layout = RunLayout(run)
    if not layout.classifiers.exists():
        shutil.copytree(RunLayout(source).classifiers, layout.classifiers)
    if not layout.evaluation(AGENT).summary.exists():
        evaluate_agent(cfg, run, AGENT)


def markdown(results: list[dict]) -> str:
    lines = [
        "| variant | --set | steps | steps/s | validation best / final | agent fused % [95 % CI] "
        "| random | sweep | agent - random [95 % CI] | agent - sweep | new views (agent / random) "
        "| refused % (agent / random) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def diff(d: dict | None) -> str:
        if not d:
            return "-"
        lo, hi = d["ci95"]
        return f"{100 * d['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"

    for r in results:
        p = r["policies"]
        a, rnd, sw = p["agent"], p["random"], p["sweep"]
        lines.append(
            f"| {r['variant']} | {' '.join(r['sets']) or '(preset)'} | {r['steps']} | "
            f"{r['steps_per_second']} | {r['best_validation']:+.3f} / {r['final_validation']:+.3f} | "
            f"{100 * a['fused']:.1f} [{100 * a['ci95'][0]:.0f}, {100 * a['ci95'][1]:.0f}] | "
            f"{100 * rnd['fused']:.1f} | {100 * sw['fused']:.1f} | "
            f"{diff(r['agent_minus'].get('random'))} | {diff(r['agent_minus'].get('sweep'))} | "
            f"{a['new_views']:.1f} / {rnd['new_views']:.1f} | "
            f"{100 * a['refused']:.0f} / {100 * rnd['refused']:.0f} |"
        )
    return "\n".join(lines) + "\n"


KS = (1, 2, 3, 5, 10)
#: the k at which the agent's paired difference to random views and the sweep is shown (the
#: issue's goal is at 2 and 3 views)
DIFF_KS = (2, 3, 10)


def _mean_ci(values: list[float], signed: bool = False, scale: float = 100, digits: int = 1) -> str:
    """Mean and 95 % t-interval over seeds, in % (``scale`` 100)."""
    import numpy as np
    from scipy import stats

    v = scale * np.asarray(values, dtype=float)
    f = f"{'+' if signed else ''}.{digits}f"
    if len(v) < 2:
        return f"{v.mean():{f}}"
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return f"{v.mean():{f}} [{v.mean() - half:{f}}, {v.mean() + half:{f}}]"


def summary(roots: list[Path]) -> str:
    """Per variant and policy, over the seeds (--root folders) that have it: label-free accuracy
    after k actions (fused; most confident after all), the agent minus random views (paired per
    seed, then over seeds), refused actions and new views per episode."""
    from nbv.results import load_policy_metrics
    from nbv.run import RunLayout

    lines = [
        f"Over {len(roots)} seeds (one agent per seed and variant; the same classifiers and "
        "evaluation starts): mean [95 % t-interval over seeds], %.",
        "",
        "| variant | policy | seeds | "
        + " | ".join(f"fused after {k}" for k in KS)
        + " | most confident after 10 | "
        + " | ".join(f"agent - {b} (fused, {k})" for b in ("random", "sweep") for k in DIFF_KS)
        + " | refused | new views |",
        "|---|---|---|" + "---|" * (len(KS) + 3 + 2 * len(DIFF_KS)),
    ]
    rows: list[tuple[str, str, tuple[str, ...]]] = [
        (name, AGENTS.get(name, AGENT), ("agent", "random", "sweep")) for name in VARIANTS
    ]
    rows.append((BASELINES, AGENT, BASELINE_POLICIES))
    for name, agent, policies in rows:
        runs = [r / name for r in roots if RunLayout(r / name).evaluation(agent).summary.exists()]
        if not runs:
            continue
        for policy in policies:
            if not all(RunLayout(r).evaluation(agent).metrics(policy).exists() for r in runs):
                continue  # a baseline this search did not evaluate
            per: dict[str, list[float]] = {}
            for run in runs:
                files = RunLayout(run).evaluation(agent)
                m = load_policy_metrics(files.metrics(policy))
                av = m["accuracy_vs_actions"]
                for k in KS:
                    per.setdefault(f"f{k}", []).append(av["fused"][k])
                per.setdefault("mc", []).append(av["most_confident"][10])
                per.setdefault("refused", []).append(m["refused_actions"])
                per.setdefault("views", []).append(m["new_views_per_episode"])
                if policy == "agent":  # paired per seed (the same starts), then over seeds
                    for b in ("random", "sweep"):
                        other = load_policy_metrics(files.metrics(b))["accuracy_vs_actions"]
                        for k in DIFF_KS:
                            d = av["fused"][k] - other["fused"][k]
                            per.setdefault(f"d{b}{k}", []).append(d)
            views = sum(per["views"]) / len(per["views"])
            diffs = [
                _mean_ci(per[f"d{b}{k}"], signed=True) if policy == "agent" else ""
                for b in ("random", "sweep")
                for k in DIFF_KS
            ]
            lines.append(
                f"| {name} | {agent + ' (learned)' if policy == 'agent' else policy} | "
                f"{len(runs)} | "
                + " | ".join(_mean_ci(per[f"f{k}"]) for k in KS)
                + f" | {_mean_ci(per['mc'])} | "
                + " | ".join(diffs)
                + f" | {_mean_ci(per['refused'])} | {views:.1f} |"
            )
    return "\n".join(lines) + "\n"


#: the label-free baselines of issue 30's search, evaluated once per seed (``--baselines
#: --baseline-policies ...``); the strongest of them per seed is the one to beat
LABEL_FREE = ("random", "sweep", "fixed_tour")
SEARCH_KS = (1, 2, 3, 10)


#: issue 30's second criterion, named before the standard search ran: the validation C_diff of
#: the fused decision after each of the first three actions, averaged over k (the goal is at
#: k <= 3; the training's own criterion is the decision after the last action)
VALIDATION_KS = (1, 2, 3)


def validation_by_k(run: Path, agent: str, ks: tuple[int, ...] = VALIDATION_KS) -> dict:
    """The best model of ``agent`` in ``run`` on the run's validation starts (the training's
    validation env and episodes, never the evaluation's): the fused decision's C_diff after
    each k of ``ks`` (per object, then over objects, as the training's validation), and their
    mean (``mean_k``); kept in ``agents/<agent>/validation_by_k.json``."""
    import numpy as np

    from nbv.agent.backend import load_policy
    from nbv.agent.validation import run_validation, validation_starts
    from nbv.env import NextBestViewEnv
    from nbv.io import atomic_write_json
    from nbv.run import RunLayout, open_run
    from nbv.stages.agents import agent_config

    layout = RunLayout(run)
    cache = layout.agent(agent).dir / "validation_by_k.json"
    if cache.exists():
        return json.loads(cache.read_text())
    _, cfg = open_run(run)
    name, acfg = agent_config(cfg, agent)
    env = NextBestViewEnv(acfg, run=run, threads=1)
    try:
        starts = validation_starts(acfg, env.n_classes, layout.validation_starts(acfg.scene.mode))
        model = load_policy(layout.agent(name).best, acfg, env, "retrain it")
        row = run_validation(model, env, starts, max(ks), fused_after=ks)
    finally:
        env.close()
    out = {f"k{k}": row[f"fused_cdiff_after_{k}"] for k in ks}
    out["mean_k"] = float(np.mean([out[f"k{k}"] for k in ks]))
    atomic_write_json(cache, out)
    return out


def search_summary(roots: list[Path]) -> str:
    """Issue 30's table: per variant over the seeds (--root folders) that have it, the
    selection criterion (the best validation C_diff of the fused decision, on the validation
    starts) first, then on the evaluation starts the agent's fused accuracy after k actions, and
    the agent minus the strongest label-free baseline of each seed (of :data:`LABEL_FREE`, the
    highest fused accuracy after all actions, in the seed's ``baselines`` folder: the same
    starts), mean [95 % t-interval over seeds]."""
    from nbv.results import TrainingSummary, load_policy_metrics
    from nbv.run import RunLayout

    strongest: dict[Path, tuple[str, dict]] = {}
    for root in roots:
        files = RunLayout(root / BASELINES).evaluation(AGENT)
        have = [p for p in LABEL_FREE if files.metrics(p).exists()]
        if have:
            fused = {
                p: load_policy_metrics(files.metrics(p))["accuracy_vs_actions"]["fused"]
                for p in have
            }
            best = max(have, key=lambda p: fused[p][10])
            strongest[root] = (best, fused[best])
    lines = [
        "Mean [95 % t-interval over seeds]; validation: the best fused C_diff on the validation "
        "starts (what the variant is chosen by); the rest on the evaluation starts, %.",
        "Strongest label-free baseline per seed: "
        + ", ".join(f"{r.name}: {b}" for r, (b, _) in strongest.items()),
        "",
        "| variant | seeds | validation fused C_diff | validation fused C_diff, mean over "
        f"k = {', '.join(map(str, VALIDATION_KS))} | "
        + " | ".join(f"agent fused after {k}" for k in SEARCH_KS)
        + " | "
        + " | ".join(f"agent - strongest ({k})" for k in SEARCH_KS)
        + " | refused | new views |",
        "|---|---|---|---|" + "---|" * (2 * len(SEARCH_KS) + 2),
    ]
    for name in VARIANTS:
        agent = AGENTS.get(name, AGENT)
        runs = [r for r in roots if RunLayout(r / name).evaluation(agent).summary.exists()]
        if not runs:
            continue
        per: dict[str, list[float]] = {}
        for root in runs:
            layout = RunLayout(root / name)
            t = TrainingSummary.load(layout.agent(agent).training)
            per.setdefault("val", []).append(t.best_validation_fused_cdiff)
            per.setdefault("val_k", []).append(validation_by_k(root / name, agent)["mean_k"])
            m = load_policy_metrics(layout.evaluation(agent).metrics("agent"))
            fused = m["accuracy_vs_actions"]["fused"]
            for k in SEARCH_KS:
                per.setdefault(f"f{k}", []).append(fused[k])
                if root in strongest:
                    per.setdefault(f"d{k}", []).append(fused[k] - strongest[root][1][k])
            per.setdefault("refused", []).append(m["refused_actions"])
            per.setdefault("views", []).append(m["new_views_per_episode"])
        val = _mean_ci(per["val"], signed=True, scale=1, digits=3)  # C_diff, not %
        val_k = _mean_ci(per["val_k"], signed=True, scale=1, digits=3)
        lines.append(
            f"| {name} | {len(runs)} | {val} | {val_k} | "
            + " | ".join(_mean_ci(per[f"f{k}"]) for k in SEARCH_KS)
            + " | "
            + " | ".join(
                _mean_ci(per[f"d{k}"], signed=True) if per.get(f"d{k}") else "-" for k in SEARCH_KS
            )
            + f" | {_mean_ci(per['refused'])} | {sum(per['views']) / len(per['views']):.1f} |"
        )
    return "\n".join(lines) + "\n"


def validation_figure(roots: list[Path], out: Path, column: str = "mean_cdiff") -> None:
    """Validation ``column`` (mean_cdiff: per view; fused_cdiff: the fused decision's, issue
    30's criterion) vs training steps, one colour per variant, one line per seed (--root), from
    each variant's agents/<agent>/validation.csv."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.axhline(0.0, color="0.4", lw=0.8)
    colours = {name: f"C{i}" for i, name in enumerate(VARIANTS)}
    seen: set[str] = set()
    for root in roots:
        for name in VARIANTS:
            path = root / name / "agents" / AGENTS.get(name, AGENT) / "validation.csv"
            if not path.exists():
                continue
            with path.open() as fh:
                rows = list(csv.DictReader(fh))
            ax.plot(
                [int(r["step"]) for r in rows],
                [float(r[column]) for r in rows],
                color=colours[name],
                marker="o",
                ms=3,
                alpha=0.8,
                label=None if name in seen else name,
            )
            seen.add(name)
    ax.set_xlabel("training steps")
    ax.set_ylabel(
        "validation mean C_diff (per view)"
        if column == "mean_cdiff"
        else "validation C_diff of the fused decision"
    )
    ax.set_title(f"{AGENT} (paper_obs+fused_reward: agent5), one line per seed", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path, required=True, help="a run with trained classifiers")
    ap.add_argument("--root", type=Path, default=ROOT / "runs" / "variants")
    ap.add_argument("--preset", default="standard", help="the variants' preset (as --source's)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=10, help="evaluation starts per object")
    ap.add_argument(
        "--init-from-source",
        action="store_true",
        help="start each variant's agent where the preset starts it (agent5-deployable from "
        "agent4-deployable), taking that agent from --source; without it, from scratch",
    )
    ap.add_argument(
        "--baselines",
        action="store_true",
        help=f"also evaluate {', '.join(BASELINE_POLICIES)} in --root/{BASELINES} (no agent)",
    )
    ap.add_argument(
        "--baseline-policies",
        nargs="+",
        default=list(BASELINE_POLICIES),
        help=f"the policies --baselines evaluates (issue 30's search: {' '.join(LABEL_FREE)})",
    )
    ap.add_argument(
        "--figure",
        nargs="+",
        type=Path,
        help="only summarise these --root folders (seeds): --root/summary.md (mean and interval "
        "over seeds) and --root/validation.png",
    )
    args = ap.parse_args()
    if args.figure:
        args.root.mkdir(parents=True, exist_ok=True)
        validation_figure(args.figure, args.root / "validation.png")
        validation_figure(args.figure, args.root / "validation_fused.png", "fused_cdiff")
        text = summary(args.figure)
        (args.root / "summary.md").write_text(text)
        search = search_summary(args.figure)
        (args.root / "search.md").write_text(search)
        print(text + "\n" + search)
        return 0
    args.root.mkdir(parents=True, exist_ok=True)
    out = args.root / "results.json"
    results = json.loads(out.read_text()) if out.exists() else []
    for name in args.variants:
        if any(r["variant"] == name for r in results):
            continue
        print(f"== {name}", flush=True)
        results.append(
            run_variant(
                name,
                args.source,
                args.root,
                args.preset,
                args.steps,
                args.seed,
                args.episodes,
                args.init_from_source,
            )
        )
        out.write_text(json.dumps(results, indent=1))
        (args.root / "results.md").write_text(markdown(results))
    if args.baselines:
        print(f"== {BASELINES} ({', '.join(args.baseline_policies)})", flush=True)
        run_baselines(
            args.source,
            args.root,
            args.preset,
            args.seed,
            args.episodes,
            tuple(args.baseline_policies),
        )
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
