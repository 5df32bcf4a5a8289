"""Dev tool: measure the scene (IK accuracy, reachability, render cost, arm triangle count).

Writes one JSON document to stdout (progress goes to stderr). The numbers in docs/SCENE.md come
from it. Timings are medians over repeats on whatever machine runs it: indicative only, and
sensitive to other processes sharing the cores.

Run from the repository root:
    .venv/bin/python tools/measure_scene.py > scene_measurements.json
    .venv/bin/python tools/measure_scene.py --poses 100 --repeats 10   # faster, rougher
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from typing import Any

import numpy as np

from nbv.config import ArmConfig, SceneConfig, load_config
from nbv.geometry import quat_to_matrix
from nbv.sim.arm import Arm, kinova_definition
from nbv.sim.scene import Scene
from nbv.sim.world import World, import_pybullet


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def pct(values: list[float] | np.ndarray, q: float) -> float | None:
    v = np.asarray(values, dtype=np.float64)
    return None if v.size == 0 else float(np.percentile(v, q))


# ----------------------------------------------------------------------------- IK
def ik_stats(results: list[Any], seconds: list[float], cfg: ArmConfig) -> dict[str, Any]:
    reach = np.array([r.reachable for r in results])
    dp = np.array([r.position_error_m for r in results]) * 1e3
    dr = np.array([r.orientation_error_deg for r in results])
    t = np.array(seconds) * 1e3
    ok = reach
    return {
        "poses": len(results),
        "reachable_fraction": round(float(reach.mean()), 4),
        "reachable_position_error_mm": {
            "median": pct(dp[ok], 50),
            "p90": pct(dp[ok], 90),
            "max": pct(dp[ok], 100),
        },
        "reachable_orientation_error_deg": {
            "median": pct(dr[ok], 50),
            "p90": pct(dr[ok], 90),
            "max": pct(dr[ok], 100),
        },
        "reachable_within_0.1mm_and_0.05deg": round(
            float(np.mean((dp[ok] <= 0.1) & (dr[ok] <= 0.05))) if ok.any() else 0.0, 4
        ),
        "unreachable_position_error_mm": {
            "median": pct(dp[~ok], 50),
            "p10": pct(dp[~ok], 10),
            "min": pct(dp[~ok], 0),
        },
        "ms_per_solve": {
            "median_all": pct(t, 50),
            "mean_all": float(t.mean()),
            "median_reachable": pct(t[ok], 50),
            "median_unreachable": pct(t[~ok], 50),
        },
        "tolerance": {
            "position_mm": cfg.position_tolerance_m * 1e3,
            "orientation_deg": cfg.orientation_tolerance_deg,
        },
    }


def solve_all(scene: Scene, poses: np.ndarray, warm: bool) -> tuple[list[Any], list[float]]:
    results, seconds = [], []
    scene.reset_arm()
    for pose in poses:
        t0 = time.perf_counter()
        results.append(scene.move_to(pose, warm_start=warm))
        seconds.append(time.perf_counter() - t0)
    return results, seconds


def approach_bins(scene: Scene, poses: np.ndarray, results: list[Any]) -> list[dict[str, Any]]:
    """Reachable fraction against where the EE approach axis (EE z, out of the palm) points:
    cos of its angle to the horizontal direction from the robot base to the target
    (+1 = pointing away from the base, -1 = pointing back at it)."""
    z_axis = quat_to_matrix(poses[:, 3:7])[:, :, 2]
    radial = poses[:, :3].copy()
    radial[:, 2] = 0.0
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    c = np.sum(z_axis * radial, axis=1)
    reach = np.array([r.reachable for r in results])
    out = []
    for lo, hi in ((-1.0, -0.5), (-0.5, 0.0), (0.0, 0.5), (0.5, 1.0001)):
        m = (c >= lo) & (c < hi)
        out.append(
            {
                "cos_range": [lo, min(hi, 1.0)],
                "poses": int(m.sum()),
                "reachable_fraction": round(float(reach[m].mean()), 3) if m.any() else None,
            }
        )
    return out


def wrist_criterion(scene: Scene, poses: np.ndarray, results: list[Any]) -> dict[str, Any]:
    """The geometric reason for the misses: the wrist centre (joint 6, a fixed distance behind
    the EE along the approach axis) must lie within the stretched length of the arm (joint 2 to
    joint 6 in the straight "candle" pose) of the shoulder (joint 2). All lengths come from
    forward kinematics of the model, none are typed in."""
    arm = scene.arm
    assert arm is not None
    w = arm.world
    names = [
        w.call("getJointInfo", arm.body, i)[12].decode()
        for i in range(w.call("getNumJoints", arm.body))
    ]
    l2, l6 = names.index("j2s7s300_link_2"), names.index("j2s7s300_link_6")

    def pos(link: int) -> np.ndarray:
        return np.array(w.call("getLinkState", arm.body, link, computeForwardKinematics=True)[4])

    arm.set_joint_positions(np.array([0.0, np.pi, 0.0, np.pi, 0.0, np.pi, 0.0]))  # candle
    reach_m = float(np.linalg.norm(pos(l6) - pos(l2)))
    wrist_to_ee_m = float(np.linalg.norm(pos(l6) - arm.ee_pose()[:3]))
    shoulder = pos(l2)
    arm.reset_home()
    z_axis = quat_to_matrix(poses[:, 3:7])[:, :, 2]
    wrist = poses[:, :3] - wrist_to_ee_m * z_axis
    predicted = np.linalg.norm(wrist - shoulder, axis=1) < reach_m
    reach = np.array([r.reachable for r in results])
    return {
        "shoulder_j2_world_m": shoulder.round(4).tolist(),
        "j2_to_j6_stretched_m": round(reach_m, 5),
        "j6_to_ee_m": round(wrist_to_ee_m, 5),
        "predicted_reachable_fraction": round(float(predicted.mean()), 4),
        "agreement_with_ik": round(float(np.mean(predicted == reach)), 4),
        "ik_reachable_but_predicted_not": int(np.sum(reach & ~predicted)),
        "predicted_but_ik_unreachable": int(np.sum(predicted & ~reach)),
    }


def deep_restarts(scene: Scene, poses: np.ndarray, results: list[Any], n: int, k: int) -> dict:
    """Are the unreachable verdicts real? Retry n of them from k extra random joint configs."""
    arm = scene.arm
    assert arm is not None
    rng = np.random.default_rng(99)
    lo, hi = arm.lower[arm.arm_dofs], arm.upper[arm.arm_dofs]
    tried = recovered = 0
    best_errors = []
    for pose, r in zip(poses, results, strict=True):
        if r.reachable:
            continue
        if tried >= n:
            break
        tried += 1
        best = np.inf
        for _ in range(k):
            arm.set_joint_positions(rng.uniform(lo, hi))
            rr = arm.move_to(pose, warm_start=True)
            best = min(best, rr.position_error_m)
            if rr.reachable:
                recovered += 1
                break
        best_errors.append(best * 1e3)
    return {
        "unreachable_poses_retried": tried,
        "random_restarts_each": k,
        "recovered": recovered,
        "best_position_error_mm_median": pct(best_errors, 50),
    }


def fk_targets(scene: Scene, n: int, seed: int) -> dict[str, Any]:
    """Targets made by forward kinematics of random joint configs: reachable by construction,
    so this measures the solver alone (not the workspace)."""
    arm = scene.arm
    assert arm is not None
    rng = np.random.default_rng(seed)
    lo, hi = arm.lower[arm.arm_dofs], arm.upper[arm.arm_dofs]
    targets = []
    for _ in range(n):
        arm.set_joint_positions(rng.uniform(lo, hi))
        targets.append(arm.ee_pose())
    arm.reset_home()
    res = [arm.move_to(t, warm_start=False) for t in targets]
    return {
        "targets": n,
        "reached_fraction": round(float(np.mean([r.reachable for r in res])), 4),
        "position_error_mm_median": pct([r.position_error_m * 1e3 for r in res], 50),
    }


def measure_ik(cfg: SceneConfig, n: int, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with Scene(cfg, mode="robot") as scene:
        assert scene.arm is not None
        poses = scene.sample_poses(np.random.default_rng(seed), n)
        log(f"IK: {n} poses, cold start")
        cold, t_cold = solve_all(scene, poses, warm=False)
        log(f"IK: {n} poses, warm start (each from the previous solution, as in an episode)")
        warm, t_warm = solve_all(scene, poses, warm=True)
        out["uniform_rotations_cold_start"] = ik_stats(cold, t_cold, scene.arm.cfg)
        out["uniform_rotations_warm_start"] = ik_stats(warm, t_warm, scene.arm.cfg)
        out["cold_vs_warm_reachable_agreement"] = round(
            float(np.mean([a.reachable == b.reachable for a, b in zip(cold, warm, strict=True)])),
            4,
        )
        out["reachable_by_approach_axis"] = approach_bins(scene, poses, cold)
        out["wrist_reach_criterion"] = wrist_criterion(scene, poses, cold)
        log("IK: deep restarts of unreachable poses")
        out["deep_restarts"] = deep_restarts(scene, poses, cold, n=30, k=40)
        log("IK: forward-kinematics targets")
        out["fk_targets_cold_start"] = fk_targets(scene, 200, seed + 1)
    paper = dataclasses.replace(cfg, rotation_sampler="paper")
    with Scene(paper, mode="robot") as scene:
        assert scene.arm is not None
        poses = scene.sample_poses(np.random.default_rng(seed), n)
        log(f"IK: {n} poses, paper rotation sampler, cold start")
        res, t = solve_all(scene, poses, warm=False)
        out["paper_rotations_cold_start"] = ik_stats(res, t, scene.arm.cfg)
    return out


# ----------------------------------------------------------------------------- rendering
def good_pose(scene: Scene, seed: int) -> np.ndarray:
    """A reachable pose of the action box with the object fully in view (fixed by the seed)."""
    rng = np.random.default_rng(seed)
    while True:
        pose = scene.sample_poses(rng, 1)[0]
        r = scene.move_to(pose, warm_start=False)
        if r.reachable and scene.in_view():
            return r.achieved


def time_call(fn: Any, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples) * 1e3)


def measure_render(cfg: SceneConfig, repeats: int, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for size in (64, 128, 224):
        row: dict[str, Any] = {}
        c = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, size_px=size))
        with Scene(c, mode="robot") as robot, Scene(c, robot.object_set, mode="objects") as alone:
            robot.set_object(robot.n_classes - 1)  # the most complex shape of the set
            alone.set_object(alone.n_classes - 1)
            pose = good_pose(robot, seed)
            alone.move_to(pose)
            for name, scene in (("robot", robot), ("objects", alone)):
                cam = scene.camera
                row[name] = {
                    "rgb_ms": round(time_call(lambda cam=cam: cam.render(), repeats), 3),
                    "rgb_and_mask_ms": round(
                        time_call(lambda cam=cam: cam.render(segmentation=True), repeats), 3
                    ),
                }
            row["robot"]["render_both_ms"] = round(time_call(robot.render_both, repeats), 3)
            robot.reset_arm()
            row["robot_arm_at_home_out_of_view"] = {
                "rgb_ms": round(time_call(lambda: robot.camera.render(), repeats), 3)
            }
        with World() as w:  # nothing in the world: the fixed cost of a render
            from nbv.sim.camera import Camera

            cam = Camera(w, c.camera)
            row["empty_world_rgb_ms"] = round(time_call(lambda cam=cam: cam.render(), repeats), 3)
        out[f"{size}px"] = row
        log(f"render: {size} px done")
    return out


# ----------------------------------------------------------------------------- triangles
def _icosphere_42() -> np.ndarray:
    """12 icosahedron vertices + 30 normalised edge midpoints: the 42 sample directions of
    Bullet's btShapeHull (poles on z; same construction, generated here)."""
    ring = np.arctan(0.5)
    v = [(0.0, 0.0, -1.0), (0.0, 0.0, 1.0)]
    for k in range(5):
        a = np.radians(-36.0 - 72.0 * k)
        v.append((np.cos(ring) * np.cos(a), np.cos(ring) * np.sin(a), -np.sin(ring)))
        b = np.radians(-72.0 * k)
        v.append((np.cos(ring) * np.cos(b), np.cos(ring) * np.sin(b), np.sin(ring)))
    verts = np.array(v)
    d = np.linalg.norm(verts[:, None] - verts[None], axis=-1)
    edge = d[d > 1e-9].min()
    mids = [
        verts[i] + verts[j]
        for i in range(12)
        for j in range(i + 1, 12)
        if abs(d[i, j] - edge) < 1e-6
    ]
    pts = np.vstack([verts, np.array(mids)])
    return pts / np.linalg.norm(pts, axis=1, keepdims=True)


def _tinyrenderer_triangles(geometry: dict[str, Any], margin: float = 0.001) -> int:
    """Triangles PyBullet's TinyRenderer gets for one URDF cylinder/box visual: the shape (a
    cylinder as the hull of 2 x 32 rim points) is re-meshed by btShapeHull from its support
    points (with the 1 mm margin) in 42 directions; the hull of those is triangulated."""
    from scipy.spatial import ConvexHull

    dirs = _icosphere_42()
    if "cylinder" in geometry:
        r, length = geometry["cylinder"]["radius"], geometry["cylinder"]["length"]
        a = 2 * np.pi * np.arange(32) / 32
        rim = np.stack([r * np.sin(a), r * np.cos(a)], axis=1)
        pts = np.vstack([np.column_stack([rim, np.full(32, h)]) for h in (length / 2, -length / 2)])
        support = pts[np.argmax(dirs @ pts.T, axis=1)]
    else:
        half = np.asarray(geometry["box"]["size"], dtype=np.float64) / 2 - margin
        support = np.sign(dirs + 1e-12) * half
    points = np.unique(np.round(support + margin * dirs, 9), axis=0)
    return int(len(ConvexHull(points).simplices))


def triangles_from_timing(cfg: SceneConfig, repeats: int) -> dict[str, Any]:
    """Cross-check by timing at 64 px, everything out of view: the arm against 42 bodies of 80
    triangles each (an icosphere hull, what one primitive becomes at most) and 42 bodies of 12
    (a box); the arm's count is interpolated linearly between the two."""
    from scipy.spatial import ConvexHull

    from nbv.sim.camera import Camera

    cam_cfg = dataclasses.replace(cfg.camera, size_px=64)
    park = np.array([0.0, 0.0, -50.0])
    sphere = _icosphere_42() * 0.04
    cube = np.array(
        [[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)]
    )
    n_shapes = 42
    extra: dict[int, float] = {}
    for pts in (sphere, cube):
        tris = ConvexHull(pts).simplices
        with World() as w:
            cam = Camera(w, cam_cfg)
            t_empty = time_call(cam.render, repeats)
            shape = w.call(
                "createVisualShape",
                w.p.GEOM_MESH,
                vertices=pts.tolist(),
                indices=tris.ravel().tolist(),
            )
            for k in range(n_shapes):
                offset = np.array([0.0, 0.05 * (k % 6), 0.05 * (k // 6)])
                w.call(
                    "createMultiBody",
                    baseMass=0,
                    baseVisualShapeIndex=shape,
                    basePosition=(park + offset).tolist(),
                )
            extra[len(tris)] = time_call(cam.render, repeats) - t_empty
    with World() as w:
        cam = Camera(w, cam_cfg)
        t_empty = time_call(cam.render, repeats)
        arm = Arm(w, cfg.arm)
        _, quat = w.call("getBasePositionAndOrientation", arm.body)
        w.call("resetBasePositionAndOrientation", arm.body, park.tolist(), quat)
        t_arm = time_call(cam.render, repeats) - t_empty
    hi, lo = max(extra), min(extra)
    per_tri = (extra[hi] - extra[lo]) / (n_shapes * (hi - lo))
    return {
        f"ms_{n_shapes}_shapes_of_{hi}_triangles": round(extra[hi], 3),
        f"ms_{n_shapes}_shapes_of_{lo}_triangles": round(extra[lo], 3),
        "ms_arm": round(t_arm, 3),
        "us_per_triangle": round(per_tri * 1e3, 4),
        "arm_triangles_from_timing": int(round(n_shapes * lo + (t_arm - extra[lo]) / per_tri)),
    }


def measure_triangles(cfg: SceneConfig, repeats: int) -> dict[str, Any]:
    d = kinova_definition()
    counts = {"cylinder": 0, "box": 0}
    triangles = 0
    for link in d["links"].values():
        for vis in link["visuals"]:
            kind = "cylinder" if "cylinder" in vis["geometry"] else "box"
            counts[kind] += 1
            triangles += _tinyrenderer_triangles(vis["geometry"])
    return {
        "visual_primitives": counts,
        "tinyrenderer_triangles_estimate": triangles,
        "upper_bound": 80 * (counts["cylinder"] + counts["box"]),
        "method": "re-meshing of every URDF primitive as btShapeHull does it (42 support "
        "directions, 1 mm margin), triangles of the hull counted with scipy's qhull",
        "timing_cross_check": triangles_from_timing(cfg, repeats),
    }


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=500, help="random poses for the IK statistics")
    ap.add_argument("--repeats", type=int, default=30, help="renders per timing (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default="quick", help="preset or YAML file for the scene")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="config override, e.g. --set scene.arm.position_tolerance_m=0.0001 (repeatable)",
    )  # fmt: skip
    ap.add_argument("--ik-only", action="store_true", help="skip the render and triangle parts")
    args = ap.parse_args(argv)

    cfg = load_config(args.config, args.overrides).scene
    p = import_pybullet()
    t0 = time.perf_counter()
    report: dict[str, Any] = {
        "command": "python tools/measure_scene.py " + " ".join(argv or sys.argv[1:]),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "pybullet_api": p.getAPIVersion(),
            "note": "timings are medians of repeats, indicative only (shared 2-core machine)",
        },
        "scene": {
            "arm": cfg.arm.model,
            "camera_eye_m": list(cfg.camera.eye_m),
            "action_box_world_m": [
                (np.asarray(cfg.camera.eye_m) + np.asarray(cfg.box_min_m)).round(4).tolist(),
                (np.asarray(cfg.camera.eye_m) + np.asarray(cfg.box_max_m)).round(4).tolist(),
            ],
            "rotation_sampler": cfg.rotation_sampler,
            "ik_tolerance": [cfg.arm.position_tolerance_m, cfg.arm.orientation_tolerance_deg],
        },
    }
    report["ik"] = measure_ik(cfg, args.poses, args.seed)
    if not args.ik_only:
        report["render"] = measure_render(cfg, args.repeats, args.seed)
        report["arm_triangles"] = measure_triangles(cfg, args.repeats)
    report["seconds"] = round(time.perf_counter() - t0, 1)
    json.dump(report, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
