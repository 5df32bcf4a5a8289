"""The standard preset's headline seeds combined while some are known only from a document.

agent5-deployable minus the label-free baselines strongest in README's table (IK-checked
``random``, the ``fixed_tour``), points of fused accuracy after k actions: seeds 0 and 1 as
docs/RESULTS.md gives them (their run folders are gone; each value there is an exact multiple of
1/180 rounded to 0.1, restored here), the later seeds from what ``nbv results --runs`` reads
(a run folder or its digest), then the mean [95 % t-interval over the seeds] with the documents'
formula. Once every seed has a folder or a digest, ``nbv results`` makes this table itself; this
script is what README's combined row was computed with until then, from the committed digests::

    python tools/headline_seeds.py docs/results/digests/runs-standard-sweep-seed-{2,3,4}.json
"""

from __future__ import annotations

import sys
from pathlib import Path

from nbv.evaluate.report import _t_interval
from nbv.evaluate.results_doc import read_run

KS = (1, 2, 3, 5, 10)
#: docs/RESULTS.md, "The standard preset, seeds 0, 1": agent5-deployable minus each baseline
RESULTS_MD_SEEDS_0_1 = {
    "random": {1: [9.4, 6.7], 2: [6.7, 7.2], 3: [3.3, 6.1], 5: [1.7, 2.8], 10: [1.7, 1.1]},
    "fixed_tour": {1: [0.6, 6.1], 2: [2.8, 5.6], 3: [6.1, 4.4], 5: [4.4, 1.7], 10: [4.4, 1.1]},
}


def main(runs: list[Path]) -> None:
    from_runs: dict[str, dict[int, list[float]]] = {
        b: {k: [] for k in KS} for b in RESULTS_MD_SEEDS_0_1
    }
    for run in runs:
        ev = read_run(run)[0].evaluations["agent5-deployable"]
        agent = ev["agent"]["curves"]["fused"]
        print(f"{run}: agent5-deployable fused after 3 actions {100 * agent[3]:.1f} %")
        for base in from_runs:
            theirs = ev[base]["curves"]["fused"]
            for k in KS:
                from_runs[base][k].append(100 * (agent[k] - theirs[k]))
    for base, by_k in RESULTS_MD_SEEDS_0_1.items():
        print(f"agent5-deployable minus {base}")
        for k in KS:
            vals = [round(v * 1.8) / 1.8 for v in by_k[k]] + from_runs[base][k]
            ci = _t_interval(vals)
            assert ci is not None
            each = ", ".join(f"{v:+.1f}" for v in vals)
            print(f"  k = {k}: {each}: {ci[0]:+.1f} [{ci[1]:+.1f}, {ci[2]:+.1f}]")


if __name__ == "__main__":
    main([Path(p) for p in sys.argv[1:]])
