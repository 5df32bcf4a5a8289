"""Dev tool: replay finished studies' stage times through ``nbv reproduce --jobs``'s scheduler.

  .venv/bin/python tools/schedule_replay.py runs/quick-sweep/seed-0 runs/standard-sweep/seed-0

For each run folder: its stages' seconds (``timings.json``) replayed through the rule
:func:`nbv.study.run_tasks` follows (a free job takes the first ready task in
:func:`nbv.study.study_tasks`' order), for the order of today's code and for every order of the
stage kinds after the classifiers, so an order is chosen on measured stage times rather than
guessed. The image sets come first in every order (every stage reads them). Prints JSON:
per run, a lower bound (the image sets, then the rest of the work spread over ``jobs``),
today's order's replayed wall time, the best orders' and, with ``--order``, that order's
(e.g. the order before 2026-12-21: ``--order classifier_evaluation,agent,baselines,evaluation``).
A stage missing from timings.json stops the replay (it would count as 0 s).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

KINDS = ("baselines", "classifier_evaluation", "agent", "evaluation")


def stage_key(task) -> str:  # the name record_time gives a task's seconds in timings.json
    if task.kind == "classifier_evaluation":
        return "classifier_evaluate"
    return f"{'eval' if task.kind == 'evaluation' else task.kind}_{task.arg}"


def replay(tasks, seconds: dict[str, float], jobs: int) -> float:
    """The study's wall time (s) were its stages as long as ``seconds`` says: the image sets,
    then ``tasks`` scheduled as :func:`nbv.study.run_tasks` does."""
    from nbv.study import ready_tasks

    known = {t.name for t in tasks}
    pending, done, running, now = list(tasks), set(), [], 0.0
    while pending or running:
        for task in ready_tasks(pending, done, known):
            if len(running) >= jobs:
                break
            pending.remove(task)
            if stage_key(task) not in seconds:
                raise SystemExit(f"timings.json has no {stage_key(task)!r}: a study not finished?")
            running.append((now + seconds[stage_key(task)], task.name))
        running.sort()
        now, name = running.pop(0)
        done.add(name)
    return round(seconds.get("dataset", 0.0) + now, 1)


def in_order(tasks, kinds: tuple[str, ...]):
    """``tasks`` with the classifiers first, then each of ``kinds`` (each kind's own order kept)."""
    rank = {k: i for i, k in enumerate(("classifier", *kinds))}
    return sorted(tasks, key=lambda t: rank[t.kind])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--best", type=int, default=3, help="how many of the best orders to print")
    ap.add_argument("--order", help="also replay this order of " + ",".join(KINDS))
    args = ap.parse_args()
    if args.order and sorted(args.order.split(",")) != sorted(KINDS):
        ap.error(f"--order: invalid value {args.order!r} (allowed: {', '.join(KINDS)}, each once)")
    from nbv.config import load_config
    from nbv.run import RunLayout, read_times
    from nbv.study import study_tasks

    out = {}
    for run in args.runs:
        seconds = read_times(RunLayout(run).timings)
        tasks = study_tasks(load_config(run / "config.yaml"))
        first = seconds.get("dataset", 0.0)

        orders = sorted(
            (replay(in_order(tasks, perm), seconds, args.jobs), list(perm))
            for perm in itertools.permutations(KINDS)
        )
        rest = sum(seconds.values()) - first
        out[str(run)] = {
            "bound_s": round(first + rest / args.jobs, 1),
            "this_code_s": replay(tasks, seconds, args.jobs),
            "best_orders": [{"s": s, "after_classifiers": p} for s, p in orders[: args.best]],
        }
        if args.order:
            order = in_order(tasks, tuple(args.order.split(",")))
            out[str(run)]["order_s"] = replay(order, seconds, args.jobs)
        wall = read_times(RunLayout(run).wall_time, "wall time")
        if wall:
            out[str(run)]["recorded_wall_s"] = wall
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
