"""The PyBullet scene: arm IK and its honest reports, camera geometry and rendering, both scene
modes, determinism, client lifetime, and the ``nbv scene`` / ``nbv objects`` commands."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from nbv.cli import main
from nbv.config import ArmConfig, CameraConfig, SceneConfig, load_config
from nbv.errors import ConfigError
from nbv.geometry import normalize_quat, quat_angle_deg
from nbv.objects import make_object_set
from nbv.sim.arm import BUNDLED_ARMS, Arm, PoseResult, kinova_definition
from nbv.sim.camera import Camera, fov_from_focal
from nbv.sim.scene import Scene
from nbv.sim.world import World, import_pybullet

p = import_pybullet()
REPO = Path(__file__).resolve().parents[1]
VIEW_KEYS = {
    "file",
    "commanded_pose",
    "achieved_pose",
    "position_error_m",
    "orientation_error_deg",
    "reachable",
    "in_view",
    "visible_fraction",
}


def connected_clients() -> set[int]:
    """PyBullet client ids that are connected in this process (ids are reused lowest-first)."""
    return {i for i in range(64) if p.isConnected(physicsClientId=i)}


def tiny_scene_config(size_px: int = 48, **overrides: str) -> SceneConfig:
    extra = [f"scene.{k}={v}" for k, v in overrides.items()]
    return load_config("tiny", [f"scene.camera.size_px={size_px}", *extra]).scene


@pytest.fixture(scope="module")
def objects3():  # type: ignore[no-untyped-def]
    cfg = tiny_scene_config()
    o = cfg.objects
    return make_object_set(o.set, count=o.count, frame=o.frame, mesh_scale=o.mesh_scale)


@pytest.fixture(scope="module")
def robot_scene(objects3) -> Iterator[Scene]:  # type: ignore[no-untyped-def]
    with Scene(tiny_scene_config(), objects3, mode="robot") as scene:
        yield scene


@pytest.fixture(scope="module")
def objects_scene(objects3) -> Iterator[Scene]:  # type: ignore[no-untyped-def]
    with Scene(tiny_scene_config(), objects3, mode="objects") as scene:
        yield scene


def check_report(arm: Arm, result: PoseResult, target: np.ndarray) -> None:
    """A PoseResult tells the truth: the achieved pose is the EE link's, the errors are the
    real distances to the commanded pose, and reachable means within the configured tolerance."""
    target = np.concatenate([target[:3], normalize_quat(target[3:7])])
    np.testing.assert_allclose(result.commanded, target, atol=1e-12)
    np.testing.assert_allclose(result.achieved, arm.ee_pose(), atol=1e-9)
    state = arm.world.call("getLinkState", arm.body, arm.ee_link, computeForwardKinematics=True)
    np.testing.assert_allclose(result.achieved[:3], state[4], atol=1e-9)
    assert quat_angle_deg(result.achieved[3:], np.array(state[5])) < 1e-4
    dp = float(np.linalg.norm(result.achieved[:3] - target[:3]))
    dr = float(quat_angle_deg(result.achieved[3:], target[3:]))
    assert result.position_error_m == pytest.approx(dp, abs=1e-9)
    assert result.orientation_error_deg == pytest.approx(dr, abs=1e-6)
    within = dp <= arm.cfg.position_tolerance_m and dr <= arm.cfg.orientation_tolerance_deg
    assert result.reachable == within
    q = arm.joint_positions()
    lo, hi = arm.lower[arm.arm_dofs], arm.upper[arm.arm_dofs]
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)


# ----------------------------------------------------------------------------- IK (Kinova)
def test_ik_accuracy_on_random_action_box_poses(robot_scene: Scene) -> None:
    arm = robot_scene.arm
    assert arm is not None
    poses = robot_scene.sample_poses(np.random.default_rng(2024), 40)
    results = []
    for pose in poses:
        r = robot_scene.move_to(pose, warm_start=False)
        check_report(arm, r, pose)
        results.append(r)
    ok = [r for r in results if r.reachable]
    # uniform rotations: roughly 35-45 % of the action box is reachable (docs/SCENE.md)
    assert 6 <= len(ok) <= 32, len(ok)
    assert np.median([r.position_error_m for r in ok]) < 1e-3
    assert np.median([r.orientation_error_deg for r in ok]) < 0.5
    for r in ok:
        assert r.position_error_m <= arm.cfg.position_tolerance_m
        assert r.orientation_error_deg <= arm.cfg.orientation_tolerance_deg
    for r in results:
        if not r.reachable:  # misses are real misses, not rounding at the tolerance
            assert (
                r.position_error_m > arm.cfg.position_tolerance_m
                or r.orientation_error_deg > arm.cfg.orientation_tolerance_deg
            )


def test_ik_reaches_poses_made_by_forward_kinematics(robot_scene: Scene) -> None:
    """Targets the arm has been at are reachable: this isolates the solver from the workspace."""
    arm = robot_scene.arm
    assert arm is not None
    rng = np.random.default_rng(5)
    lo, hi = arm.lower[arm.arm_dofs], arm.upper[arm.arm_dofs]
    targets = []
    for _ in range(20):
        arm.set_joint_positions(rng.uniform(lo, hi))
        targets.append(arm.ee_pose())
    arm.reset_home()
    results = [arm.move_to(t, warm_start=False) for t in targets]
    for t, r in zip(targets, results, strict=True):
        assert r.reachable == (
            r.position_error_m <= arm.cfg.position_tolerance_m
            and r.orientation_error_deg <= arm.cfg.orientation_tolerance_deg
        )
        assert r.position_error_m == pytest.approx(np.linalg.norm(r.achieved[:3] - t[:3]))
    assert sum(r.reachable for r in results) >= 17


def test_unreachable_pose_is_reported_with_its_real_error(robot_scene: Scene) -> None:
    arm = robot_scene.arm
    assert arm is not None
    robot_scene.set_object(1)
    far = np.array([3.0, 0.27, 0.55, 0.0, 0.0, 0.0, 1.0])
    r = robot_scene.move_to(far, warm_start=False)
    assert r.reachable is False
    assert r.position_error_m > 1.5  # the Kinova reaches ~1 m: at least 2 m short
    check_report(arm, r, far)
    # the object goes where the hand really is, not where it was asked to go
    pos, quat = robot_scene.world.call("getBasePositionAndOrientation", robot_scene.object_body)
    np.testing.assert_allclose(pos, r.achieved[:3], atol=1e-6)


def test_warm_start_is_consistent_and_cold_start_is_reproducible(robot_scene: Scene) -> None:
    poses = robot_scene.sample_poses(np.random.default_rng(77), 5)
    robot_scene.reset_arm()
    first = [robot_scene.move_to(q, warm_start=False) for q in poses]
    robot_scene.move_to(poses[0], warm_start=True)  # arm somewhere else now
    again = [robot_scene.move_to(q, warm_start=False) for q in poses]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.achieved, b.achieved)
    robot_scene.reset_arm()
    for q in poses:
        r = robot_scene.move_to(q, warm_start=True)
        check_report(robot_scene.arm, r, q)  # type: ignore[arg-type]


def test_kinova_frames_match_the_fact_sheet(robot_scene: Scene) -> None:
    """EE frame 0.16 m beyond link 7 on its -z axis; home pose keeps the arm out of the image."""
    arm = robot_scene.arm
    assert arm is not None
    w = arm.world
    n = w.call("getNumJoints", arm.body)
    names = [w.call("getJointInfo", arm.body, i)[12].decode() for i in range(n)]
    assert names[arm.ee_link] == kinova_definition()["ee_link"] == "j2s7s300_end_effector"
    assert arm.ee_link == 9  # as in the fact sheet (pybullet link index)
    link7 = names.index("j2s7s300_link_7")
    arm.reset_home()
    s7 = w.call("getLinkState", arm.body, link7, computeForwardKinematics=True)
    ee = arm.ee_pose()
    assert np.linalg.norm(ee[:3] - np.array(s7[4])) == pytest.approx(0.16, abs=1e-6)
    np.testing.assert_allclose(arm.joint_positions(), kinova_definition()["home_joint_angles_rad"])
    robot_scene.set_object(0)
    robot_scene._place_object(np.array([0.0, 0.0, -50.0, 0.0, 0.0, 0.0, 1.0]))
    frame = robot_scene.camera.render(segmentation=True)
    assert frame.segmentation is not None
    assert not np.any(frame.segmentation == arm.body), "arm visible in its home pose"
    assert (frame.rgb == 255).all()


# ----------------------------------------------------------------------------- other arms
@pytest.mark.parametrize("model", sorted(BUNDLED_ARMS))
def test_bundled_arms_load_and_report_consistently(model: str) -> None:
    cfg = ArmConfig(model=model)
    with World() as w:
        arm = Arm(w, cfg)
        assert len(arm.arm_joints) == 7
        start = arm.ee_pose()
        rng = np.random.default_rng(1)
        targets = [start + np.r_[rng.uniform(-0.05, 0.05, 3), 0, 0, 0, 0] for _ in range(3)]
        targets.append(np.array([0.6, 0.27, 0.55, 0.0, 0.0, 0.0, 1.0]))
        for t in targets:
            r = arm.move_to(t, warm_start=True)
            check_report(arm, r, t)
        # a pose the arm has just been at is reachable again from home
        assert arm.move_to(start, warm_start=False).reachable


def test_urdf_by_path(tmp_path: Path) -> None:
    import pybullet_data

    urdf = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
    with World() as w:
        arm = Arm(w, ArmConfig(model=str(urdf), ee_link="lbr_iiwa_link_7"))
        np.testing.assert_array_equal(arm.home, np.zeros(7))  # no known home: joints at 0
        arm.set_joint_positions(np.array(BUNDLED_ARMS["kuka_iiwa"]["home"]))
        target = arm.ee_pose()  # reachable by construction
        arm.reset_home()
        r = arm.move_to(target, warm_start=False)
        check_report(arm, r, target)
        assert r.reachable


def _one_line(exc: pytest.ExceptionInfo[ConfigError]) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_bad_arm_models_give_one_line_config_errors(tmp_path: Path) -> None:
    import pybullet_data

    urdf = str(Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf")
    garbage = tmp_path / "garbage.urdf"
    garbage.write_text("this is not xml\n")
    cases = [
        (ArmConfig(model="no_such_arm"), "scene.arm.model"),
        (ArmConfig(model=str(tmp_path / "missing.urdf")), "scene.arm.model"),
        (ArmConfig(model=str(garbage)), "scene.arm.model"),
        (ArmConfig(model="kuka_iiwa", ee_link="no_such_link"), "scene.arm.ee_link"),
        (ArmConfig(model=urdf), "scene.arm.ee_link"),  # a URDF by path needs its ee_link
        (ArmConfig(model=urdf, ee_link="lbr_iiwa_link_0"), "scene.arm.ee_link"),  # base link
    ]
    before = connected_clients()
    for cfg, key in cases:
        with World() as w, pytest.raises(ConfigError) as exc:
            Arm(w, cfg)
        assert _one_line(exc).startswith(key), str(exc.value)
    # the same through a Scene: the error, and no PyBullet client left behind
    scene_cfg = dataclasses.replace(tiny_scene_config(), arm=ArmConfig(model="no_such_arm"))
    with pytest.raises(ConfigError) as exc:
        Scene(scene_cfg, mode="robot")
    assert _one_line(exc).startswith("scene.arm.model")
    assert connected_clients() == before


# ----------------------------------------------------------------------------- camera
@pytest.fixture
def world() -> Iterator[World]:
    with World() as w:
        yield w


def test_camera_projection_centre_behind_and_border(world: World) -> None:
    cfg = CameraConfig(size_px=64)
    cam = Camera(world, cfg)
    ahead = cam.eye + 0.6 * cam.forward
    uv, depth = cam.project(ahead[None])
    np.testing.assert_allclose(uv[0], [32.0, 32.0], atol=1e-9)
    assert depth[0] == pytest.approx(0.6)
    assert cam.fully_in_view(ahead[None])
    behind = cam.eye - 0.6 * cam.forward
    assert not cam.fully_in_view(behind[None])
    assert not cam.fully_in_view((cam.eye + 2.5 * cam.forward)[None])  # beyond the far plane
    # u grows to the right, v downwards
    right_uv = cam.project((ahead + 0.05 * cam.right)[None])[0][0]
    up_uv = cam.project((ahead + 0.05 * cam.up)[None])[0][0]
    assert right_uv[0] > 32 and right_uv[1] == pytest.approx(32)
    assert up_uv[1] < 32 and up_uv[0] == pytest.approx(32)
    # a 4 cm cube centred 1 px inside the left border: cut by the border
    x = (1.0 - 32.0) * 0.6 / cam.focal_px
    corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]) * 0.02
    near_border = ahead + x * cam.right + corners
    assert not cam.fully_in_view(near_border)
    assert cam.fully_in_view(ahead + corners)


def test_camera_render_format_and_white_background(world: World) -> None:
    cam = Camera(world, CameraConfig(size_px=40))
    frame = cam.render(segmentation=True)
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (40, 40, 3)
    assert (frame.rgb == 255).all()
    assert frame.segmentation is not None and (frame.segmentation == -1).all()
    assert cam.render().segmentation is None
    assert cam.render(size_px=24).rgb.shape == (24, 24, 3)


def test_focal_px_overrides_fov(world: World) -> None:
    paper = Camera(world, CameraConfig(focal_px=700.0, size_px=720, fov_deg=10.0))
    assert paper.fov_deg == pytest.approx(54.43, abs=0.01)  # the released code's numbers
    assert paper.focal_px == pytest.approx(700.0)
    cam = Camera(world, CameraConfig(focal_px=32.0, size_px=64))
    assert cam.fov_deg == pytest.approx(90.0)
    assert fov_from_focal(32.0, 64) == pytest.approx(90.0)
    default = Camera(world, CameraConfig(size_px=64))
    assert default.fov_deg == CameraConfig().fov_deg


def test_camera_rejects_degenerate_orientation(world: World) -> None:
    with pytest.raises(ConfigError, match=r"^scene\.camera\.up"):
        Camera(world, CameraConfig(direction=(1.0, 0.0, 0.0), up=(2.0, 0.0, 0.0)))
    with pytest.raises(ConfigError, match=r"^scene\.camera\.direction"):
        Camera(world, CameraConfig(direction=(0.0, 0.0, 0.0)))


@pytest.mark.parametrize("focal_px", [0.0, 40.0])
def test_projection_agrees_with_the_rendered_silhouette(objects3, focal_px: float) -> None:  # type: ignore[no-untyped-def]
    cfg = tiny_scene_config(64)
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, focal_px=focal_px))
    with Scene(cfg, objects3, mode="objects") as scene:
        scene.set_object(2)
        rng = np.random.default_rng(8)
        for pose in scene.sample_poses(rng, 3):
            scene.move_to(pose)
            frame = scene.camera.render(segmentation=True)
            assert frame.segmentation is not None
            ys, xs = np.nonzero(frame.segmentation == scene.object_body)
            uv, _ = scene.camera.project(scene.object_points_world())
            # pixel edges of the silhouette vs the projected vertex extremes, within 1.5 px
            mask_box = np.array([xs.min(), xs.max() + 1, ys.min(), ys.max() + 1])
            proj_box = np.array([uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()])
            np.testing.assert_allclose(mask_box, proj_box, atol=1.5)


# ----------------------------------------------------------------------------- scene
def test_modes(robot_scene: Scene, objects_scene: Scene) -> None:
    assert robot_scene.mode == "robot" and robot_scene.arm is not None
    assert objects_scene.mode == "objects" and objects_scene.arm is None
    assert robot_scene.n_classes == objects_scene.n_classes == 3
    with pytest.raises(ConfigError, match=r"^scene\.mode"):
        Scene(tiny_scene_config(), mode="bogus")
    with pytest.raises(ValueError):
        objects_scene.set_object(3)
    pose = np.array([0.6, 0.27, 0.55, 0.2, -0.1, 0.3, 0.9])
    r = objects_scene.move_to(pose)
    assert r.reachable and r.position_error_m == 0.0 and r.orientation_error_deg == 0.0
    np.testing.assert_allclose(r.achieved, np.r_[pose[:3], normalize_quat(pose[3:])])


def _views(scene: Scene, seed: int, n: int = 3) -> list:  # type: ignore[type-arg]
    rng = np.random.default_rng(seed)
    out = []
    for k, pose in enumerate(scene.sample_poses(rng, n)):
        scene.set_object(k % scene.n_classes)
        out.append(scene.view(pose, warm_start=False))
    return out


def test_same_seed_same_bytes_in_two_coexisting_scenes(objects3) -> None:  # type: ignore[no-untyped-def]
    cfg = tiny_scene_config(40)
    with Scene(cfg, objects3, mode="robot") as a, Scene(cfg, objects3, mode="robot") as b:
        assert a.world.id != b.world.id
        va, vb = _views(a, 11), _views(b, 11)
        vc = _views(b, 12)
    for x, y in zip(va, vb, strict=True):
        assert x.image.tobytes() == y.image.tobytes()
        np.testing.assert_array_equal(x.pose.achieved, y.pose.achieved)
        assert x.visible_fraction == y.visible_fraction and x.in_view == y.in_view
    assert not np.allclose([v.pose.commanded for v in va], [v.pose.commanded for v in vc])
    assert any(x.image.tobytes() != z.image.tobytes() for x, z in zip(va, vc, strict=True))


def test_visible_fraction(robot_scene: Scene, objects_scene: Scene) -> None:
    for v in _views(robot_scene, 3, n=6):
        assert 0.0 <= v.visible_fraction <= 1.0
    for v in _views(objects_scene, 3, n=6):
        if v.in_view:
            assert v.visible_fraction == 1.0
    v = robot_scene.view(robot_scene.sample_poses(np.random.default_rng(0), 1)[0], visibility=False)
    assert np.isnan(v.visible_fraction)


def test_object_alone_image_equals_objects_mode(robot_scene: Scene, objects_scene: Scene) -> None:
    rng = np.random.default_rng(21)
    compared = 0
    for k, pose in enumerate(robot_scene.sample_poses(rng, 6)):
        robot_scene.set_object(k % 3)
        objects_scene.set_object(k % 3)
        r = robot_scene.move_to(pose, warm_start=False)
        image, alone, fraction = robot_scene.render_both()
        ref = objects_scene.view(r.achieved).image
        diff = np.abs(alone.astype(int) - ref.astype(int)).max(axis=-1)
        assert np.count_nonzero(diff) <= 2, "object-alone image differs from objects mode"
        compared += 1
        if fraction < 1.0:  # the hand hides part of the object: the images differ
            assert image.tobytes() != alone.tobytes()
    assert compared == 6
    # the arm came back from its parking place
    np.testing.assert_allclose(robot_scene.arm.ee_pose(), r.achieved, atol=1e-9)  # type: ignore[union-attr]


def test_close_twice_and_no_leaked_clients(objects3) -> None:  # type: ignore[no-untyped-def]
    before = connected_clients()
    scenes = [Scene(tiny_scene_config(), objects3, mode=m) for m in ("robot", "objects")]
    ids = [s.world.id for s in scenes]
    assert set(ids) <= connected_clients() and len(set(ids)) == 2
    for s in scenes:
        s.close()
        s.close()
        assert not s.world.connected
    for i in ids:
        assert not p.isConnected(physicsClientId=i)
    assert connected_clients() == before
    w = World()
    wid = w.id
    w.close()
    w.close()
    assert not p.isConnected(physicsClientId=wid)


# ----------------------------------------------------------------------------- CLI
def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_scene_render_info_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "v.png"
    rc, stdout, _ = run_cli(
        ["scene", "render", "--config", "tiny", "--size", "32", "--random", "2", "--object",
         "Object_02", "--out", str(out), "--info"],
        capsys,
    )  # fmt: skip
    assert rc == 0
    records = [json.loads(line) for line in stdout.splitlines()]
    assert len(records) == 2
    from PIL import Image

    for rec in records:
        assert set(rec) == VIEW_KEYS
        assert len(rec["commanded_pose"]) == len(rec["achieved_pose"]) == 7
        assert isinstance(rec["reachable"], bool) and isinstance(rec["in_view"], bool)
        assert rec["visible_fraction"] is None or 0.0 <= rec["visible_fraction"] <= 1.0
        with Image.open(rec["file"]) as im:
            assert im.size == (32, 32)
    pose = ["0.6", "0.27", "0.55", "0", "0", "0", "2"]
    rc, stdout, _ = run_cli(
        ["scene", "render", "--config", "tiny", "--size", "32", "--mode", "objects", "--pose",
         *pose, "--out", str(out), "--info"],
        capsys,
    )  # fmt: skip
    assert rc == 0
    (rec,) = [json.loads(line) for line in stdout.splitlines()]
    assert rec["commanded_pose"] == [0.6, 0.27, 0.55, 0.0, 0.0, 0.0, 1.0]
    assert rec["reachable"] is True and rec["position_error_m"] == 0.0
    assert rec["in_view"] is True and rec["visible_fraction"] == 1.0
    assert out.is_file()


def test_cli_scene_grid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sheet.png"
    rc, stdout, _ = run_cli(
        ["scene", "grid", "--config", "tiny", "--size", "32", "--poses", "1", "--out", str(out)],
        capsys,
    )
    assert rc == 0 and str(out) in stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_objects_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, _ = run_cli(
        ["objects", "export", "--objects", "objects", "--out", str(tmp_path)], capsys
    )
    assert rc == 0 and "18" in stdout
    assert sorted(f.name for f in tmp_path.iterdir()) == [
        f"Object_{i:02d}.stl" for i in range(1, 19)
    ]


BAD_INPUTS = {
    "unknown object": ["scene", "render", "--config", "tiny", "--object", "Object_99", "--random", "1", "--out", "OUT.png"],
    "pose of 6 numbers": ["scene", "render", "--pose", "0.5", "0.27", "0.55", "0", "0", "1", "--out", "OUT.png"],
    "image too small": ["scene", "render", "--random", "1", "--set", "scene.camera.size_px=2", "--out", "OUT.png"],
    "negative count": ["scene", "render", "--random", "-1", "--out", "OUT.png"],
    "not a png": ["scene", "render", "--random", "1", "--out", "OUT.jpg"],
    "pose and random": ["scene", "render", "--random", "1", "--pose", "0.5", "0.27", "0.55", "0", "0", "0", "1", "--out", "OUT.png"],
    "no out": ["scene", "render", "--random", "1"],
    "unknown arm": ["scene", "render", "--config", "tiny", "--random", "1", "--set", "scene.arm.model=ur5", "--out", "OUT.png"],
    "camera up along direction": ["scene", "render", "--config", "tiny", "--random", "1", "--set", "scene.camera.up=[1,0,0]", "--out", "OUT.png"],
    "grid without poses": ["scene", "grid", "--poses", "0", "--out", "OUT.png"],
    "grid image too small": ["scene", "grid", "--size", "4", "--out", "OUT.png"],
    "unknown object set": ["objects", "export", "--objects", "nonsense", "--out", "OUT"],
    "object set under --set": ["objects", "export", "--set", "objects", "--out", "OUT"],
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_cli_bad_input_is_one_line_exit_2(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in BAD_INPUTS[case]]
    rc, stdout, stderr = run_cli(argv, capsys)
    assert rc == 2
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("nbv: error: "), stderr
    assert "Traceback" not in stderr and stdout == ""
    assert not any(tmp_path.iterdir()), "wrote output despite the error"


@pytest.mark.parametrize(
    "argv",
    [
        ["scene", "render", "--config", "tiny", "--object", "Foo", "--random", "1"],
        ["scene", "render", "--pose", "1", "2", "3"],
    ],
)
def test_cli_errors_in_a_real_process(argv: list[str], tmp_path: Path) -> None:
    """Whole process, fds included: PyBullet's own output must not add lines."""
    proc = subprocess.run(
        [sys.executable, "-m", "nbv.cli", *argv, "--out", str(tmp_path / "v.png")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1 and proc.stderr.startswith("nbv: error: ")


def test_cli_info_stdout_is_pure_json_in_a_real_process(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "nbv.cli", "scene", "render", "--config", "tiny", "--size", "32",
         "--random", "1", "--out", str(tmp_path / "v.png"), "--info"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (line,) = proc.stdout.splitlines()
    assert set(json.loads(line)) == VIEW_KEYS
    assert "pybullet build time" not in proc.stderr + proc.stdout


@pytest.mark.parametrize("mode", ["objects", "robot"])
def test_the_hand_view_is_a_crop_of_the_full_frame(objects3, mode: str) -> None:  # type: ignore[no-untyped-def]
    """The hand view at 128 px equals the full frame at 2048 px sampled at the window's pixel
    centres: the same silhouettes (IoU >= 0.9) and nearly the same pixels. (At 64 px the
    silhouettes are too small for an IoU test: one pixel of rim is ~15 % of a 250-px one.)"""
    size, big_size = 128, 2048
    cfg = tiny_scene_config(size, **{"camera.view": "hand", "camera.window_m": "0.2"})
    with Scene(cfg, objects3, mode=mode) as scene:
        full = Camera(scene.world, dataclasses.replace(cfg.camera, view="full", size_px=big_size))
        rng = np.random.default_rng(3)
        compared = 0
        for k, pose in enumerate(scene.sample_poses(rng, 30)):
            scene.set_object(k % scene.n_classes)
            if not scene.move_to(pose).reachable or not scene.in_view():
                continue
            hand = scene.camera.render(segmentation=True)
            assert hand.segmentation is not None
            ours = hand.segmentation == scene.object_body
            if ours.sum() < 200:  # the hand hides the object: nothing to compare
                continue
            big = full.render(segmentation=True)
            assert big.segmentation is not None
            w, f = scene.camera.window, full.field
            centres = (np.arange(size) + 0.5) / size
            a = w.left + centres * (w.right - w.left)  # columns
            b = w.top - centres * (w.top - w.bottom)  # rows
            u = (big_size * (a - f.left) / (f.right - f.left)).astype(int)
            v = (big_size * (f.top - b) / (f.top - f.bottom)).astype(int)
            theirs = big.segmentation[v[:, None], u[None, :]] == scene.object_body
            iou = (ours & theirs).sum() / (ours | theirs).sum()
            assert iou >= 0.9, iou
            crop = big.rgb[v[:, None], u[None, :]]
            diff = np.abs(hand.rgb.astype(int) - crop.astype(int)).mean()
            assert diff < 4.0, diff
            compared += 1
            if compared == 3:
                break
        assert compared == 3


def test_the_hand_window_follows_the_object_and_must_fit_the_camera(objects3) -> None:  # type: ignore[no-untyped-def]
    cfg = tiny_scene_config(64, **{"camera.view": "hand", "camera.window_m": "0.2"})
    with Scene(cfg, objects3, mode="objects") as scene:
        scene.set_object(0)
        cam = scene.camera
        ahead = np.array([*(cam.eye + 0.6 * cam.forward), 0.0, 0.0, 0.0, 1.0])
        scene.move_to(ahead)
        uv, _ = cam.project(ahead[None, :3])
        np.testing.assert_allclose(uv[0], [32.0, 32.0], atol=1e-9)  # the frame at the centre
        assert scene.in_view()
        # the window is 0.2 m wide at the object's depth: a point 0.09 m to the side is inside
        # (near the right border), one 0.11 m to the side is outside
        near_edge = cam.project((ahead[:3] + 0.09 * cam.right)[None])[0][0]
        assert 60 < near_edge[0] < 64
        assert cam.project((ahead[:3] + 0.11 * cam.right)[None])[0][0][0] > 64
        # moved sideways, the window goes with it: the object stays centred
        side = ahead.copy()
        side[:3] += 0.05 * cam.up
        scene.move_to(side)
        np.testing.assert_allclose(cam.project(side[None, :3])[0][0], [32.0, 32.0], atol=1e-9)
        assert scene.in_view() and scene.in_view(ahead)
        # a window that leaves the camera's field of view is out of view, though the object
        # is inside its own window
        f = cam.field
        edge = cam.eye + 0.6 * cam.forward + 0.6 * f.right * cam.right  # at the frame's border
        assert not scene.in_view(np.array([*edge, 0.0, 0.0, 0.0, 1.0]))
        # the full view of the same camera sees that pose is cut too, and the centre pose in view
        full = Scene(tiny_scene_config(64), objects3, mode="objects")
        try:
            full.set_object(0)
            assert full.in_view(ahead) and not full.in_view(np.array([*edge, 0.0, 0.0, 0.0, 1.0]))
        finally:
            full.close()
