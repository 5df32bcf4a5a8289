"""The scene of the paper: an arm holding one object in front of a static camera.

Two modes (paper Sec. IV): ``robot`` - the object's origin is fixed at the arm's end-effector frame
(zero offset, fingers open, so the hand occludes it as in the paper); ``objects`` - no arm, the
object itself is placed at the commanded pose. Built once (bodies, shapes), randomised per call
(which object, which pose).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from nbv.config import SceneConfig
from nbv.errors import ConfigError
from nbv.geometry import normalize_quat, quat_angle_deg, sample_poses
from nbv.objects import ObjectSet, TriangleMesh
from nbv.sim.arm import Arm, PoseResult
from nbv.sim.camera import Camera
from nbv.sim.world import World

_PARK = (0.0, 0.0, -50.0)  # far below the camera: out of every image


class View(NamedTuple):
    """One observation of the scene."""

    image: np.ndarray  # (H, W, 3) uint8
    pose: PoseResult
    in_view: bool  # the image border does not cut the object
    visible_fraction: (
        float  # visible object pixels / pixels of the object alone (NaN: not measured)
    )


class SceneState(NamedTuple):
    """The part of the simulator a move changes."""

    joints: np.ndarray | None  # the arm's joint angles (None: objects mode)
    object_pose: np.ndarray  # (7,)


def _flat_shaded(mesh: TriangleMesh) -> tuple[list[list[float]], list[int], list[list[float]]]:
    """Per-triangle vertices with face normals (box faces stay flat under TinyRenderer)."""
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    verts = tri.reshape(-1, 3)
    norms = np.repeat(normals, 3, axis=0)
    return verts.tolist(), list(range(len(verts))), norms.tolist()


class Scene:
    """A PyBullet world with the camera, the arm (robot mode) and the held object."""

    def __init__(
        self,
        cfg: SceneConfig,
        object_set: ObjectSet | None = None,
        mode: str | None = None,
    ) -> None:
        self.cfg = cfg
        self.mode = mode or cfg.mode
        if self.mode not in ("robot", "objects"):
            raise ConfigError(f"scene.mode: invalid value {self.mode!r} (allowed: robot, objects)")
        self.object_set = object_set or ObjectSet.from_config(cfg.objects)
        self.world = World()
        try:
            self.camera = Camera(self.world, cfg.camera)
            self.arm = Arm(self.world, cfg.arm) if self.mode == "robot" else None
        except BaseException:
            self.world.close()
            raise
        eye = np.asarray(cfg.camera.eye_m)
        self.box_lo_m = eye + np.asarray(cfg.box_min_m)
        self.box_hi_m = eye + np.asarray(cfg.box_max_m)
        self._visual: dict[int, int] = {}
        self._points = [np.unique(m.vertices, axis=0) for m in self.object_set.meshes]
        self.object_index = -1
        self.object_body = -1
        self.object_pose = np.array([*_PARK, 0.0, 0.0, 0.0, 1.0])

    # ------------------------------------------------------------------ objects
    @property
    def n_classes(self) -> int:
        return len(self.object_set.names)

    def set_object(self, index: int) -> None:
        """Hold object ``index`` (a class index of the object set) from now on."""
        if not 0 <= index < self.n_classes:
            raise ValueError(f"object index {index} out of range 0..{self.n_classes - 1}")
        if index == self.object_index:
            return
        if index not in self._visual:
            verts, idx, normals = _flat_shaded(self.object_set.meshes[index])
            self._visual[index] = self.world.call(
                "createVisualShape",
                self.world.p.GEOM_MESH,
                vertices=verts,
                indices=idx,
                normals=normals,
                rgbaColor=list(self.cfg.objects.colour_rgba),
            )
        if self.object_body >= 0:
            self.world.call("removeBody", self.object_body)
        self.object_body = self.world.call(
            "createMultiBody",
            baseMass=0,
            baseVisualShapeIndex=self._visual[index],
            basePosition=_PARK,
        )
        self.object_index = index
        self._place_object(self.object_pose)

    def _place_object(self, pose: np.ndarray) -> None:
        self.object_pose = np.asarray(pose, dtype=np.float64)
        self.camera.aim(self.object_pose[:3])  # the hand view follows the held object's frame
        if self.object_body >= 0:
            self.world.call(
                "resetBasePositionAndOrientation",
                self.object_body,
                pose[:3].tolist(),
                pose[3:7].tolist(),
            )

    # ------------------------------------------------------------------ poses
    def sample_poses(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` random poses in the action box (world frame), with the configured rotation sampler."""
        return sample_poses(rng, n, self.box_lo_m, self.box_hi_m, self.cfg.rotation_sampler)

    def move_to(
        self,
        pose: np.ndarray,
        warm_start: bool = True,
        refuse_unreachable: bool = False,
        restarts: int | None = None,
    ) -> PoseResult:
        """Put the object at ``pose``: via the arm's IK (robot mode) or directly (objects mode).

        ``refuse_unreachable``: like a real controller, an arm that cannot reach the pose does not
        move; the result reports the unchanged pose and its distance from the target. Poses the
        reach test rules out are refused without solving (docs/SCENE.md). Otherwise the arm goes
        to the closest pose the IK found. ``restarts``: random IK restarts (default
        ``scene.arm.ik_restarts``).
        """
        pose = np.asarray(pose, dtype=np.float64)
        target = np.concatenate([pose[:3], normalize_quat(pose[3:7])])
        if self.arm is None:
            result = PoseResult(target, target.copy(), 0.0, 0.0, True)
        elif refuse_unreachable:
            before_q, before = self.arm.joint_positions(), self.object_pose.copy()
            solved: PoseResult | None = None
            if not self.arm.clearly_unreachable(target):
                solved = self.arm.move_to(target, warm_start, restarts)
            if solved is not None and solved.reachable:
                result = solved
            else:
                self.arm.set_joint_positions(before_q)
                dp = float(np.linalg.norm(before[:3] - target[:3]))
                result = PoseResult(
                    target, before, dp, float(quat_angle_deg(before[3:], target[3:])), False
                )
        else:
            result = self.arm.move_to(target, warm_start=warm_start, restarts=restarts)
        self._place_object(result.achieved)
        return result

    def state(self) -> SceneState:
        """What a move changes (the arm's joints, the object's pose), to put back with :meth:`restore`."""
        joints = None if self.arm is None else self.arm.joint_positions()
        return SceneState(joints, self.object_pose.copy())

    def restore(self, state: SceneState) -> None:
        """Put the arm and the object back as :meth:`state` found them."""
        if self.arm is not None and state.joints is not None:
            self.arm.set_joint_positions(state.joints)
        self._place_object(state.object_pose)

    def reset_arm(self) -> None:
        if self.arm is not None:
            self.arm.reset_home()

    # ------------------------------------------------------------------ observing
    def object_points_world(self, pose: np.ndarray | None = None) -> np.ndarray:
        """The object's mesh vertices in the world, at its current pose or at ``pose``."""
        from nbv.geometry import transform_points

        pose = self.object_pose if pose is None else np.asarray(pose, dtype=np.float64)
        return transform_points(self._points[self.object_index], pose[:3], pose[3:7])

    def in_view(self, pose: np.ndarray | None = None) -> bool:
        """Whether the object, where it is now or at ``pose``, lies fully inside the image (in
        the hand view: inside the window around its frame, and the window inside the camera's
        field of view)."""
        pose = self.object_pose if pose is None else np.asarray(pose, dtype=np.float64)
        return self.camera.fully_in_view(self.object_points_world(pose), pose[:3])

    def render(self) -> np.ndarray:
        return self.camera.render().rgb

    def render_both(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(image as the scene is, image of the object alone, visible fraction of the object).

        The object-alone image is rendered with the arm parked out of sight, so it shows the
        object at exactly the same pose; its mask gives the unoccluded pixel count.
        """
        frame = self.camera.render(segmentation=True)
        assert frame.segmentation is not None
        seen = int(np.count_nonzero(frame.segmentation == self.object_body))
        if self.arm is None:
            return frame.rgb, frame.rgb, 1.0 if seen else 0.0
        base_pos, base_quat = self.world.call("getBasePositionAndOrientation", self.arm.body)
        self.world.call("resetBasePositionAndOrientation", self.arm.body, _PARK, base_quat)
        alone = self.camera.render(segmentation=True)
        self.world.call("resetBasePositionAndOrientation", self.arm.body, base_pos, base_quat)
        assert alone.segmentation is not None
        total = int(np.count_nonzero(alone.segmentation == self.object_body))
        return frame.rgb, alone.rgb, (seen / total if total else 0.0)

    def view(self, pose: np.ndarray, visibility: bool = True, warm_start: bool = True) -> View:
        """Move to ``pose``, render, and measure whether the object is in view."""
        return self.observe(self.move_to(pose, warm_start=warm_start), visibility)

    def observe(self, result: PoseResult, visibility: bool = True) -> View:
        """Render the scene as it is now (after ``result``), and measure the object's visibility."""
        if visibility:
            image, _, fraction = self.render_both()
        else:
            image, fraction = self.render(), float("nan")
        return View(image, result, self.in_view(), fraction)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
