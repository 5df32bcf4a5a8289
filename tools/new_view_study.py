"""Dev tool: how fast the classifier's output decorrelates as the view turns or shifts, the
measurement behind ``env.new_view_min_rotation_deg`` and ``env.new_view_min_position_m``.

From random start poses of the run's evaluation kind (each object, ``--starts`` each, robot
mode unless --mode says otherwise) it looks at the start pose turned by each angle of
--angles about a random axis (and shifted by each distance of --shifts along the action box's depth, x, the only side
long enough; a shift that would leave the box is skipped, not clipped)
with the env's own look-ahead (views the arm cannot reach or that leave the image are
skipped), and compares the classifier's log-probabilities there with the start view's:
their Pearson correlation over the classes, the mean over pairs. The floor is the same number
for two independent start views of the same object. A turn whose correlation has fallen
halfway from 1 to the floor gives evidence about as new as a view from elsewhere.

  .venv/bin/python tools/new_view_study.py --run runs/quick --classifier robot_pre

Prints a table; --json writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    la, lb = np.log(np.clip(a, 1e-9, 1.0)), np.log(np.clip(b, 1e-9, 1.0))
    return float(np.corrcoef(la, lb)[0, 1])


def main(argv: list[str] | None = None) -> int:
    from nbv.env import NextBestViewEnv
    from nbv.geometry import axis_angle_to_quat
    from nbv.policies.baselines import turned

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--classifier", default="robot_pre")
    parser.add_argument("--mode", default="robot", choices=("robot", "objects"))
    parser.add_argument("--starts", type=int, default=4, help="start poses per object")
    parser.add_argument(
        "--angles", type=float, nargs="+", default=[2, 5, 10, 15, 20, 30, 45, 60, 90, 135, 180]
    )
    parser.add_argument(
        "--shifts", type=float, nargs="+", default=[0.005, 0.01, 0.02, 0.05, 0.1, 0.2]
    )
    parser.add_argument("--axes", type=int, default=2, help="random axes (directions) per start")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    env = NextBestViewEnv(
        run=args.run,
        overrides=[f"env.classifier={args.classifier}", f"scene.mode={args.mode}"],
        threads=1,
    )
    rng = np.random.default_rng(args.seed)
    turns: dict[float, list[float]] = {a: [] for a in args.angles}
    shifts: dict[float, list[float]] = {d: [] for d in args.shifts}
    floor: list[float] = []
    try:
        env.reset(seed=args.seed)
        for obj in range(env.n_classes):
            env.scene.set_object(obj)
            poses = [env.start_pose() for _ in range(args.starts)]
            start_probs = []
            for pose in poses:
                _, info = env.reset(options={"object": obj, "pose": pose})
                base = np.asarray(info["probabilities"], dtype=np.float64)
                start_probs.append(base)
                start = env.achieved_pose
                for _ in range(args.axes):
                    axis = rng.normal(size=3)
                    for a in args.angles:
                        q = axis_angle_to_quat(axis / np.linalg.norm(axis), np.radians(a))
                        seen = env.look_ahead(env.box.from_pose(turned(start, q)))
                        if seen.probabilities is not None and seen.in_view:
                            turns[a].append(_corr(base, seen.probabilities))
                    # shifts along the box's depth (x: 0.4 m; y and z span 0.1 m only), the
                    # side that keeps the whole shift inside the box; none: skipped, never
                    # clipped (a clipped shift is a shorter one)
                    sign = rng.choice([-1.0, 1.0])
                    for d in args.shifts:
                        pose2 = None
                        for s in (sign, -sign):
                            p = start.copy()
                            p[0] += s * d
                            if env.box.lo[0] <= p[0] <= env.box.hi[0]:
                                pose2 = p
                                break
                        if pose2 is None:
                            continue
                        seen = env.look_ahead(env.box.from_pose(pose2))
                        if seen.probabilities is not None and seen.in_view:
                            shifts[d].append(_corr(base, seen.probabilities))
            for i in range(len(start_probs)):
                for j in range(i + 1, len(start_probs)):
                    floor.append(_corr(start_probs[i], start_probs[j]))
    finally:
        env.close()
    f = float(np.mean(floor))
    half = (1.0 + f) / 2.0
    out = {
        "run": str(args.run),
        "classifier": args.classifier,
        "mode": args.mode,
        "floor_independent_views": f,
        "halfway": half,
        "turn_deg": {str(a): [float(np.mean(v)) if v else None, len(v)] for a, v in turns.items()},
        "shift_m": {str(d): [float(np.mean(v)) if v else None, len(v)] for d, v in shifts.items()},
    }
    print(
        f"correlation of log-probabilities with the start view's ({args.classifier}, {args.mode} mode)"
    )
    print(f"two independent views of the same object: {f:.3f}; halfway to it: {half:.3f}")
    print("| turn (deg) | correlation | pairs |\n|---|---|---|")
    for a, v in turns.items():
        print(f"| {a:g} | {np.mean(v):.3f} | {len(v)} |" if v else f"| {a:g} | - | 0 |")
    print("\n| shift (m) | correlation | pairs |\n|---|---|---|")
    for d, v in shifts.items():
        print(f"| {d:g} | {np.mean(v):.3f} | {len(v)} |" if v else f"| {d:g} | - | 0 |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
