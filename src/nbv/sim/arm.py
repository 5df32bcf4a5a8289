"""Arms: the generated Kinova Gen2 j2s7s300 primitive model, PyBullet's bundled arms, any URDF.

Pose control is an absolute end-effector pose -> joint angles by an iterated, limit-aware IK
(solve, set joints, measure, repeat; then restarts). The first implementation's single default IK
call missed by ~12 cm median; here the achieved pose and its error are always reported, and a pose
that cannot be reached within tolerance is reported as unreachable, never silently accepted.
"""

from __future__ import annotations

import json
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple
from xml.sax.saxutils import quoteattr

import numpy as np

from nbv.config import ArmConfig
from nbv.errors import ConfigError
from nbv.geometry import normalize_quat, quat_angle_deg, quat_to_matrix
from nbv.sim.world import World, c_stdout_to_stderr

# a start whose error shrinks by less than 10 % in one solve is dropped (measured on 700 poses
# solved from the current and home joints only: 0.98 -> 0.9 refuses 1 more of 584 reachable
# poses and makes a refusal 35 % cheaper; with the random restarts too, tools/measure_scene.py
# finds the same reachable poses)
_STAGNATION = 0.9

KINOVA_DATA = Path(__file__).with_name("j2s7s300.json")

#: Bundled PyBullet arms: URDF inside pybullet_data, end-effector link, home angles, base pose.
BUNDLED_ARMS: dict[str, dict[str, Any]] = {
    "kuka_iiwa": {
        "urdf": "kuka_iiwa/model.urdf",
        "ee_link": "lbr_iiwa_link_7",
        "home": (0, 0.6, 0, -1.2, 0, 1.0, 0),
    },
    "franka_panda": {
        "urdf": "franka_panda/panda.urdf",
        "ee_link": "panda_grasptarget",
        "home": (0, -0.3, 0, -2.2, 0, 2.0, 0.8),
    },
}


class PoseResult(NamedTuple):
    """What a move achieved. Poses are (x, y, z, qx, qy, qz, qw) in world coordinates."""

    commanded: np.ndarray
    achieved: np.ndarray
    position_error_m: float
    orientation_error_deg: float
    reachable: bool


@lru_cache(maxsize=1)
def kinova_definition() -> dict[str, Any]:
    return json.loads(KINOVA_DATA.read_text())


def _fmt(v: Any) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def kinova_urdf() -> str:
    """URDF text of the Kinova Gen2 j2s7s300 with primitive links, coloured like the real arm.

    Same joints, limits and inertials as the URDF of the first implementation; the link meshes are
    replaced by cylinders/boxes fitted to them (silhouette IoU 0.92 in front of the default camera),
    which also keeps rendering cheap (TinyRenderer cost grows with visual triangles).
    """
    d = kinova_definition()
    rgba = _fmt(d["colour_rgba"])
    out = ['<?xml version="1.0"?>', f'<robot name="{d["name"]}">']
    out.append(f'  <material name="kinova"><color rgba="{rgba}"/></material>')
    for name, link in d["links"].items():
        out.append(f"  <link name={quoteattr(name)}>")
        # links without inertial data get a tiny one (silences PyBullet; nothing is simulated)
        inertial = link["inertial"] or {
            "mass": 1e-3,
            "origin_xyz": [0, 0, 0],
            "origin_rpy": [0, 0, 0],
            "inertia": {"ixx": 1e-6, "ixy": 0, "ixz": 0, "iyy": 1e-6, "iyz": 0, "izz": 1e-6},
        }
        if inertial:
            i = inertial["inertia"]
            out.append(
                f'    <inertial><origin xyz="{_fmt(inertial["origin_xyz"])}" rpy="{_fmt(inertial["origin_rpy"])}"/>'
                f'<mass value="{inertial["mass"]}"/><inertia ixx="{i["ixx"]}" ixy="{i["ixy"]}" ixz="{i["ixz"]}" '
                f'iyy="{i["iyy"]}" iyz="{i["iyz"]}" izz="{i["izz"]}"/></inertial>'
            )
        for vis in link["visuals"]:
            geom = vis["geometry"]
            if "cylinder" in geom:
                g = f'<cylinder radius="{geom["cylinder"]["radius"]}" length="{geom["cylinder"]["length"]}"/>'
            else:
                g = f'<box size="{_fmt(geom["box"]["size"])}"/>'
            out.append(
                f'    <visual><origin xyz="{_fmt(vis["origin_xyz"])}" rpy="{_fmt(vis["origin_rpy"])}"/>'
                f'<geometry>{g}</geometry><material name="kinova"/></visual>'
            )
        out.append("  </link>")
    for j in d["joints"]:
        jtype = "revolute" if j["type"] == "continuous" else j["type"]
        out.append(f"  <joint name={quoteattr(j['name'])} type={quoteattr(jtype)}>")
        out.append(
            f"    <parent link={quoteattr(j['parent'])}/><child link={quoteattr(j['child'])}/>"
        )
        out.append(f'    <origin xyz="{_fmt(j["origin_xyz"])}" rpy="{_fmt(j["origin_rpy"])}"/>')
        if jtype == "revolute":
            out.append(f'    <axis xyz="{_fmt(j["axis"])}"/>')
            out.append(
                f'    <limit lower="{j["lower"]}" upper="{j["upper"]}" effort="{j["effort"]}" velocity="{j["velocity"]}"/>'
            )
        out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def kinova_reach() -> tuple[np.ndarray, float, float]:
    """(shoulder position, wrist-centre offset behind the EE, largest shoulder-to-wrist distance)
    of the j2s7s300, from its joint origins: joint 2 is the shoulder, joint 6 the wrist centre."""
    joints = {j["name"]: j for j in kinova_definition()["joints"]}

    def length(name: str) -> float:
        return float(np.linalg.norm(joints[f"j2s7s300_joint_{name}"]["origin_xyz"]))

    shoulder = np.array([0.0, 0.0, length("1") + abs(joints["j2s7s300_joint_2"]["origin_xyz"][2])])
    reach = length("3") + length("4") + length("5") + length("6")
    wrist_offset = length("7") + length("end_effector")
    return shoulder, wrist_offset, reach


class Arm:
    """An arm in a :class:`World`, driven by absolute end-effector poses."""

    def __init__(self, world: World, cfg: ArmConfig) -> None:
        self.world = world
        self.cfg = cfg
        p = world.p
        home: tuple[float, ...] | None = None
        if cfg.model == "j2s7s300":
            with tempfile.TemporaryDirectory(prefix="nbv-urdf-") as tmp:
                path = Path(tmp) / "j2s7s300.urdf"
                path.write_text(kinova_urdf())
                with c_stdout_to_stderr():
                    self.body = world.call("loadURDF", str(path), useFixedBase=True)
            ee_name = kinova_definition()["ee_link"]
            home = tuple(kinova_definition()["home_joint_angles_rad"])
        elif cfg.model in BUNDLED_ARMS:
            import pybullet_data

            spec = BUNDLED_ARMS[cfg.model]
            with c_stdout_to_stderr():
                self.body = world.call(
                    "loadURDF",
                    str(Path(pybullet_data.getDataPath()) / spec["urdf"]),
                    useFixedBase=True,
                )
            ee_name = cfg.ee_link or spec["ee_link"]
            home = spec["home"]
        else:
            path = Path(cfg.model)
            if path.suffix.lower() != ".urdf" or not path.is_file():
                raise ConfigError(
                    f"scene.arm.model: invalid value {cfg.model!r} (allowed: j2s7s300, "
                    f"{', '.join(BUNDLED_ARMS)}, or the path of an existing .urdf file)"
                )
            try:
                with c_stdout_to_stderr():
                    self.body = world.call("loadURDF", str(path), useFixedBase=True)
            except p.error as exc:
                raise ConfigError(
                    f"scene.arm.model: PyBullet cannot load {str(path)!r} ({exc})"
                ) from None
            ee_name = cfg.ee_link
        self._index_joints(ee_name)
        self.home = np.array(home[: len(self.arm_joints)] if home else self.rest, dtype=np.float64)
        self._reach = kinova_reach() if cfg.model == "j2s7s300" else None
        self.reset_home()

    def clearly_unreachable(self, target: np.ndarray, margin_m: float = 0.03) -> bool:
        """Whether the wrist centre the pose needs lies beyond the stretched arm (Kinova only).

        Here it skips the random IK restarts (the pose is still solved from the current and the
        home configuration and reported with its real error); the env refuses such a step
        without solving and draws start poses that pass it (docs/SCENE.md: this test predicts
        the IK outcome for 99 % of poses).
        """
        if self._reach is None:
            return False
        shoulder, wrist_offset, reach = self._reach
        approach = quat_to_matrix(target[3:7])[:, 2]  # the EE z axis points out of the palm
        wrist = target[:3] - wrist_offset * approach
        return bool(np.linalg.norm(wrist - shoulder) > reach + margin_m)

    # ------------------------------------------------------------------ structure
    def _index_joints(self, ee_name: str) -> None:
        p, w = self.world.p, self.world
        n = w.call("getNumJoints", self.body)
        names, movable, lower, upper = [], [], [], []
        for i in range(n):
            info = w.call("getJointInfo", self.body, i)
            names.append(info[12].decode())
            if info[2] in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                movable.append(i)
                lo, hi = float(info[8]), float(info[9])
                if hi < lo:  # PyBullet marks "no limit" with lower > upper
                    lo, hi = -2 * np.pi, 2 * np.pi
                lower.append(lo)
                upper.append(hi)
        if ee_name not in names:
            raise ConfigError(
                f"scene.arm.ee_link: invalid value {ee_name!r} (links of this URDF: {', '.join(names)})"
            )
        self.ee_link = names.index(ee_name)
        self.movable = movable
        self.lower, self.upper = np.array(lower), np.array(upper)
        # the IK chain: movable joints that are ancestors of the end-effector link
        parents = {i: w.call("getJointInfo", self.body, i)[16] for i in range(n)}
        chain, j = set(), self.ee_link
        while j >= 0:
            chain.add(j)
            j = parents[j]
        self.arm_dofs = [k for k, i in enumerate(movable) if i in chain]
        self.arm_joints = [movable[k] for k in self.arm_dofs]
        if not self.arm_joints:
            raise ConfigError(f"scene.arm.ee_link: {ee_name!r} is not moved by any joint")
        self.rest = np.clip(
            np.zeros(len(self.arm_joints)), self.lower[self.arm_dofs], self.upper[self.arm_dofs]
        )

    # ------------------------------------------------------------------ state
    def joint_positions(self) -> np.ndarray:
        states = self.world.call("getJointStates", self.body, self.arm_joints)
        return np.array([s[0] for s in states])

    def set_joint_positions(self, q: np.ndarray) -> None:
        for j, v in zip(self.arm_joints, q, strict=True):
            self.world.call("resetJointState", self.body, j, float(v))

    def reset_home(self) -> None:
        """The paper's home pose, in which the arm is outside the image."""
        for j in self.movable:
            self.world.call("resetJointState", self.body, j, 0.0)
        self.set_joint_positions(self.home)

    def ee_pose(self) -> np.ndarray:
        state = self.world.call(
            "getLinkState", self.body, self.ee_link, computeForwardKinematics=True
        )
        return np.concatenate([state[4], normalize_quat(np.array(state[5]))])

    # ------------------------------------------------------------------ IK
    def _errors(self, target: np.ndarray) -> tuple[np.ndarray, float, float]:
        pose = self.ee_pose()
        return (
            pose,
            float(np.linalg.norm(pose[:3] - target[:3])),
            float(quat_angle_deg(pose[3:], target[3:])),
        )

    def move_to(
        self, pose: np.ndarray, warm_start: bool = True, restarts: int | None = None
    ) -> PoseResult:
        """Move the end effector to ``pose`` (x, y, z, qx, qy, qz, qw); report what was achieved.

        ``warm_start`` starts from the current joints (continuity within an episode); otherwise
        from the home pose, so the result depends on the pose alone (reproducible image sets).
        Restarts from the home pose and from a fixed list of ``restarts`` random configurations
        (default ``ik_restarts``) follow when the first solve misses the tolerance.
        """
        cfg = self.cfg
        target = np.concatenate([np.asarray(pose[:3], dtype=np.float64), normalize_quat(pose[3:7])])
        lo, hi = self.lower, self.upper
        # PyBullet's arguments that do not change between solves, converted once
        limits = {"lowerLimits": lo.tolist(), "upperLimits": hi.tolist()}
        limits["jointRanges"] = (hi - lo).tolist()
        position, orientation = target[:3].tolist(), target[3:].tolist()
        starts = [self.joint_positions()] if warm_start else []
        starts.append(self.home)
        if not self.clearly_unreachable(target):  # restarts only where they can help
            rng = np.random.default_rng(12345)  # fixed: the same pose always gets the same restarts
            for _ in range(cfg.ik_restarts if restarts is None else restarts):
                starts.append(rng.uniform(lo[self.arm_dofs], hi[self.arm_dofs]))
        best: tuple[float, np.ndarray, np.ndarray, float, float] | None = None
        for start in starts:
            q = np.clip(start, lo[self.arm_dofs], hi[self.arm_dofs])
            self.set_joint_positions(q)
            previous = np.inf
            for _ in range(cfg.ik_outer_iterations):
                full = np.zeros(len(self.movable))
                full[self.arm_dofs] = q
                sol = self.world.call(
                    "calculateInverseKinematics",
                    self.body,
                    self.ee_link,
                    position,
                    orientation,
                    **limits,
                    restPoses=full.tolist(),
                    maxNumIterations=cfg.ik_inner_iterations,
                    residualThreshold=cfg.ik_residual_m,
                )
                q = np.clip(np.asarray(sol)[self.arm_dofs], lo[self.arm_dofs], hi[self.arm_dofs])
                self.set_joint_positions(q)
                achieved, dp, dr = self._errors(target)
                score = dp / max(cfg.position_tolerance_m, 1e-9) + dr / max(
                    cfg.orientation_tolerance_deg, 1e-9
                )
                if best is None or score < best[0]:
                    best = (score, q.copy(), achieved, dp, dr)
                if dp <= cfg.position_tolerance_m and dr <= cfg.orientation_tolerance_deg:
                    break
                if score > _STAGNATION * previous:  # stagnated: this start will not get there
                    break
                previous = score
            if (
                best is not None
                and best[3] <= cfg.position_tolerance_m
                and best[4] <= cfg.orientation_tolerance_deg
            ):
                break
        assert best is not None
        _, q, achieved, dp, dr = best
        self.set_joint_positions(q)
        reachable = dp <= cfg.position_tolerance_m and dr <= cfg.orientation_tolerance_deg
        return PoseResult(target, achieved, dp, dr, reachable)
