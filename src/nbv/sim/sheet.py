"""Images of the scene for people: single renders with their pose report, and the contact sheet."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import SceneConfig, view_words
from nbv.errors import ConfigError
from nbv.objects import ObjectSet
from nbv.sim.scene import Scene, View


def resolve_object(names: tuple[str, ...] | list[str], key: str) -> int:
    """A class given by name (``Object_03``) or by 0-based index."""
    if key in names:
        return list(names).index(key)
    try:
        index = int(key)
    except ValueError:
        index = -1
    if not 0 <= index < len(names):
        raise ConfigError(
            f"--object: invalid value {key!r} (allowed: an index 0..{len(names) - 1} or a name such as {names[0]})"
        )
    return index


def view_record(view: View) -> dict[str, Any]:
    """One JSON-able line describing a view (``nbv scene render --info``)."""
    r = view.pose
    return {
        "commanded_pose": [round(float(x), 6) for x in r.commanded],
        "achieved_pose": [round(float(x), 6) for x in r.achieved],
        "position_error_m": float(r.position_error_m),
        "orientation_error_deg": float(r.orientation_error_deg),
        "reachable": bool(r.reachable),
        "in_view": bool(view.in_view),
        "visible_fraction": None
        if np.isnan(view.visible_fraction)
        else round(float(view.visible_fraction), 4),
    }


def sample_good_poses(
    scene: Scene, rng: np.random.Generator, n: int, max_tries: int = 200
) -> np.ndarray:
    """Poses the arm reaches (robot mode) and where every object of the set is fully in view."""
    out: list[np.ndarray] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > max_tries * n:
            raise ConfigError(
                f"scene: found only {len(out)} of {n} reachable in-view poses in {tries} tries; "
                "check scene.box_min_m/box_max_m, the camera and the arm"
            )
        pose = scene.sample_poses(rng, 1)[0]
        result = scene.move_to(pose, warm_start=False)
        if not result.reachable:
            continue
        ok = True
        for k in range(scene.n_classes):
            scene.set_object(k)
            if not scene.in_view():
                ok = False
                break
        if ok:
            out.append(result.commanded)
    return np.array(out)


def contact_sheet(
    cfg: SceneConfig, out: Path, n_poses: int = 4, seed: int = 0, size_px: int = 96
) -> Path:
    """A labelled grid: one row per object, for each of ``n_poses`` random poses the object alone
    and held by the arm, at the same pose. What a newcomer sees first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = dataclasses.replace(cfg.camera, size_px=size_px)
    cfg = dataclasses.replace(cfg, camera=cam)
    objects = ObjectSet.from_config(cfg.objects)
    rng = np.random.default_rng(seed)
    with Scene(cfg, objects, mode="robot") as robot, Scene(cfg, objects, mode="objects") as alone:
        poses = sample_good_poses(robot, rng, n_poses)
        n = robot.n_classes
        fig, axes = plt.subplots(
            n, 2 * n_poses, figsize=(2 * n_poses * 1.1, n * 1.1 + 0.6), squeeze=False
        )
        for row in range(n):
            robot.set_object(row)
            alone.set_object(row)
            for j, pose in enumerate(poses):
                for m, scene in enumerate((alone, robot)):
                    ax = axes[row, 2 * j + m]
                    ax.imshow(scene.view(pose, visibility=False, warm_start=False).image)
                    ax.set_xticks([])
                    ax.set_yticks([])
                    if row == 0:
                        ax.set_title(f"pose {j + 1}\n{'object' if m == 0 else 'robot'}", fontsize=7)
                    if j == 0 and m == 0:
                        ax.set_ylabel(objects.names[row].replace("_", " "), fontsize=7)
        fig.suptitle(
            f"nbv scene: {n} TEOS L1 shapes ({cfg.objects.set}), {size_px} px, "
            f"{view_words(cfg.camera.view, cfg.camera.window_used_m)}, camera eye {list(cfg.camera.eye_m)}",
            fontsize=8,
        )
        fig.tight_layout(pad=0.3, rect=(0, 0, 1, 1 - 0.5 / (n * 1.1 + 0.6)))
        out.parent.mkdir(parents=True, exist_ok=True)
        from nbv.io import atomic_save_with

        atomic_save_with(out, lambda p: fig.savefig(p, dpi=110, format="png"))
        plt.close(fig)
    return out
