"""Dev tool: robot-mode SAC training speed (issue 29's loops), medians of several runs.

  OMP_NUM_THREADS=1 .venv/bin/python tools/bench_training.py --run runs/standard
  # with SBX installed (pip install -e ".[sbx]"): every loop of nbv bench, both backends
  OMP_NUM_THREADS=1 .venv/bin/python tools/bench_training.py --run runs/standard --sbx

nbv bench's training loops (:data:`nbv.bench.harness.TRAINING_LOOPS`: stable-baselines3's SAC
with 1 env serial and with agent.overlap, 2 subprocess and 2 batched envs with 2 updates per
call, 2 envs with agent.overlap; with --sbx SBX's loops too) and one more, 1 env with
agent.overlap and vec_env=batched (the worker moves and renders, this process updates and
classifies), interleaved. Prints JSON; measure on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="standard")
    ap.add_argument("--run", type=Path, default=None, help="a run with M(S_objects) (optional)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--sbx", action="store_true", help="nbv bench's loops, SB3's and SBX's SAC")
    ap.add_argument(
        "--overlap-only",
        action="store_true",
        help="only the serial 1-env loop and the agent.overlap variants (1 env, 1 batched env, 2 envs)",
    )
    args = ap.parse_args()
    from nbv.bench.harness import TRAINING_LOOPS, bench_training_loop
    from nbv.config import load_config

    cfg = load_config(args.config)
    # nbv bench's loops (SBX's with --sbx), and the overlapped env with its forward here
    loops = {k: v for k, v in TRAINING_LOOPS.items() if args.sbx or v[2] == "sb3"}
    loops["1env_batched_overlapped"] = (1, "batched", "sb3", True)
    if args.overlap_only:  # the serial 1-env loop and the overlapped ones
        loops = {k: v for k, v in loops.items() if v[3] or k == "1env"}
    runs: dict[str, list[float]] = {}
    for _ in range(args.reps):
        for key, (n, kind, backend, overlap) in loops.items():
            v = bench_training_loop(cfg, args.steps, args.run, "robot", n, kind, backend, overlap)
            runs.setdefault(key, []).append(v)
        print({k: round(v[-1], 1) for k, v in runs.items()}, flush=True)
    out = {
        k: {"runs": [round(x, 1) for x in v], "median": round(statistics.median(v), 1)}
        for k, v in runs.items()
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
