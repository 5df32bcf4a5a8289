"""TEOS L1 meshes against the shared reference geometry, box-union meshing, mesh I/O, object sets."""

from __future__ import annotations

import itertools
import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nbv.errors import ConfigError, DataError
from nbv.objects import (
    DEFAULT_COLOUR_RGBA,
    OBJECT_SETS,
    TriangleMesh,
    boxes_to_mesh,
    class_names,
    export_object_set,
    make_object_set,
    read_mesh,
    teos_boxes_mm,
    teos_mesh,
    teos_mesh_transform_mm,
    write_stl,
)

# the fact sheet of the 36 TEOS L1 shapes (a copy of shared/reference/teos_l1_boxes.json), kept
# in the repository so that a clone anywhere runs these tests
REFERENCE = Path(__file__).resolve().parent / "data" / "teos_l1_boxes.json"
ALL_NAMES = class_names("complete")
MM3_PER_M3 = 1e9
GRID_STEP_MM = 2.5
GRID_JITTER_MM = np.array([0.3183, 0.7071, 1.1415])  # keeps sample points off every face and edge


@cache
def reference() -> dict[str, Any]:
    return json.loads(REFERENCE.read_text())


def reference_boxes_mm(name: str) -> np.ndarray:
    """Base + the shape's cuboids from the shared fact sheet, as (N, 6) rows."""
    facts = reference()
    kind, k = name.split("_")
    extra = facts["objects" if kind == "Object" else "distractors"][str(int(k))]
    return np.array([[*b["min"], *b["max"]] for b in facts["base"] + extra], dtype=np.float64)


def unit_cube() -> TriangleMesh:
    return boxes_to_mesh([[0, 0, 0, 1, 1, 1]])


# ---------------------------------------------------------------------- helpers for the checks


def inside_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), dtype=bool)
    for box in boxes:
        inside |= np.all((points > box[:3]) & (points < box[3:]), axis=1)
    return inside


def inside_mesh_by_ray_parity(
    mesh: TriangleMesh, xs: np.ndarray, columns_yz: np.ndarray
) -> np.ndarray:
    """(C, X) inside flags of the points (xs[k], y_c, z_c): count crossings of a ray along +x.

    Independent of how the mesh was built: only its triangles are used. Fails loudly if a ray
    passes (numerically) through a triangle edge, where parity would be ambiguous.
    """
    tri = mesh.triangles
    a, d1, d2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    det = d1[:, 1] * d2[:, 2] - d1[:, 2] * d2[:, 1]
    crossing = np.abs(det) > 1e-12  # faces parallel to the ray never cross it
    a, d1, d2, det = a[crossing], d1[crossing], d2[crossing], det[crossing]
    q = columns_yz[:, None, :] - a[None, :, 1:]  # (C, T, 2)
    u = (q[..., 0] * d2[:, 2] - q[..., 1] * d2[:, 1]) / det
    v = (d1[:, 1] * q[..., 1] - d1[:, 2] * q[..., 0]) / det
    w = 1.0 - u - v
    margin = np.minimum(np.minimum(u, v), w)
    assert not np.any(np.abs(margin) < 1e-9), (
        "a sample ray grazes a triangle edge; change the jitter"
    )
    col, t = np.nonzero(margin > 0)
    x_hit = a[t, 0] + u[col, t] * d1[t, 0] + v[col, t] * d2[t, 0]
    counts = np.zeros((len(columns_yz), len(xs)), dtype=np.int64)
    np.add.at(counts, col, xs[None, :] < x_hit[:, None])
    return counts % 2 == 1


def voxel_iou(mesh_mm: TriangleMesh, boxes_mm: np.ndarray) -> float:
    lo, hi = boxes_mm[:, :3].min(axis=0) - 5.0, boxes_mm[:, 3:].max(axis=0) + 5.0
    axes = [np.arange(lo[a], hi[a], GRID_STEP_MM) + GRID_JITTER_MM[a] for a in range(3)]
    yy, zz = np.meshgrid(axes[1], axes[2], indexing="ij")
    columns = np.stack([yy.ravel(), zz.ravel()], axis=1)
    in_mesh = inside_mesh_by_ray_parity(mesh_mm, axes[0], columns)  # (C, X)
    points = np.stack(
        [
            np.tile(axes[0], len(columns)),
            np.repeat(columns[:, 0], len(axes[0])),
            np.repeat(columns[:, 1], len(axes[0])),
        ],
        axis=1,
    )
    in_boxes = inside_boxes(points, boxes_mm).reshape(len(columns), len(axes[0]))
    return float((in_mesh & in_boxes).sum() / (in_mesh | in_boxes).sum())


# --------------------------------------------------------------------- TEOS vs the reference


@pytest.mark.parametrize("name", ALL_NAMES)
def test_package_boxes_and_transforms_match_reference(name: str) -> None:
    np.testing.assert_array_equal(teos_boxes_mm(name), reference_boxes_mm(name))
    rotation, translation_mm = teos_mesh_transform_mm(name)
    np.testing.assert_array_equal(rotation, reference()["mesh_transforms"][name]["R"])
    np.testing.assert_array_equal(translation_mm, reference()["mesh_transforms"][name]["t"])


def test_volumes_match_reference_and_object_formula() -> None:
    volumes = reference()["volumes_mm3"]
    for name in ALL_NAMES:
        volume_mm3 = teos_mesh(name).volume * MM3_PER_M3
        assert volume_mm3 == pytest.approx(volumes[name], rel=1e-9), name
        assert teos_mesh(name, "common").volume * MM3_PER_M3 == pytest.approx(
            volumes[name], rel=1e-9
        )
    for k in range(1, 19):
        assert teos_mesh(f"Object_{k:02d}").volume * MM3_PER_M3 == pytest.approx(
            144000 + 24000 * (k - 1), rel=1e-9
        )


def test_bounds_match_original_mesh_files() -> None:
    """The original frame reproduces each STL's bounding box (the reference rounds to 1 um)."""
    bboxes = reference()["bbox_mm_in_mesh_frame"]
    for name in ALL_NAMES:
        np.testing.assert_allclose(
            teos_mesh(name).bounds * 1000.0, bboxes[name], atol=1e-3, err_msg=name
        )


def test_common_frame_bounds_are_the_boxes() -> None:
    for name in ALL_NAMES:
        boxes = teos_boxes_mm(name)
        expected = np.stack([boxes[:, :3].min(axis=0), boxes[:, 3:].max(axis=0)]) * 0.001
        np.testing.assert_allclose(teos_mesh(name, "common").bounds, expected, atol=1e-12)


def test_teos_meshes_are_watertight_and_free_of_non_manifold_contacts() -> None:
    """No TEOS shape has cells touching only along an edge or at a corner: no vertex was split,
    so every vertex position is unique and no face has zero area."""
    for name in ALL_NAMES:
        mesh = teos_mesh(name)
        assert mesh.is_watertight(), name
        assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices), name
        tri = mesh.triangles
        assert np.all(
            np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0
        ), name


def test_voxel_iou_against_reference_boxes_is_one() -> None:
    for name in ALL_NAMES:
        mesh_mm = teos_mesh(name, "common").scaled(1000.0)
        assert voxel_iou(mesh_mm, reference_boxes_mm(name)) == 1.0, name


def test_teos_mesh_is_cached_and_read_only() -> None:
    mesh = teos_mesh("Object_05")
    assert teos_mesh("Object_05") is mesh
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0


def test_teos_mesh_rejects_unknown_name_and_frame() -> None:
    with pytest.raises(ConfigError, match="Object_19"):
        teos_mesh("Object_19")
    with pytest.raises(ConfigError, match="scene.objects.frame"):
        teos_mesh("Object_01", "world")


# ------------------------------------------------------------------------------- class sets


def test_class_names() -> None:
    assert OBJECT_SETS == ("objects", "distractors", "complete")
    objects, distractors = class_names("objects"), class_names("distractors")
    assert objects == [f"Object_{k:02d}" for k in range(1, 19)]
    assert distractors == [f"Distractor_{k:02d}" for k in range(1, 19)]
    assert class_names("complete") == objects + distractors
    assert DEFAULT_COLOUR_RGBA == (0.8, 0.8, 0.8, 1.0)
    with pytest.raises(ConfigError, match="scene.objects.set"):
        class_names("all")


def test_builtin_object_sets() -> None:
    complete = make_object_set("complete")
    assert len(complete) == 36 and complete.names[18] == "Distractor_01"
    first = make_object_set("objects", count=3)
    assert first.names == ("Object_01", "Object_02", "Object_03")
    assert first.meshes[2] is teos_mesh("Object_03")
    common = make_object_set("distractors", count=1, frame="common")
    assert common.meshes[0] is teos_mesh("Distractor_01", "common")
    assert "distractors" in common.source


def test_object_set_errors_name_key_value_and_allowed() -> None:
    with pytest.raises(
        ConfigError,
        match=r"scene\.objects\.set: 'nonsense' is neither.*objects, distractors, complete",
    ):
        make_object_set("nonsense")
    with pytest.raises(
        ConfigError, match=r"scene\.objects\.count: 19 exceeds the 18 classes.*0 \(all\) to 18"
    ):
        make_object_set("objects", count=19)
    with pytest.raises(ConfigError, match=r"scene\.objects\.count: -1"):
        make_object_set("objects", count=-1)
    with pytest.raises(ConfigError, match=r"scene\.objects\.frame: 'world'.*original, common"):
        make_object_set("objects", frame="world")


def test_folder_object_set_round_trip(tmp_path: Path) -> None:
    original = make_object_set("objects", count=3)
    paths = export_object_set(original, tmp_path / "meshes")
    assert [p.name for p in paths] == ["Object_01.stl", "Object_02.stl", "Object_03.stl"]
    loaded = make_object_set(str(tmp_path / "meshes"))
    assert loaded.names == original.names
    for before, after in zip(original.meshes, loaded.meshes, strict=True):
        assert after.is_watertight()
        assert after.volume == pytest.approx(before.volume, rel=1e-5)
        np.testing.assert_allclose(after.bounds, before.bounds, atol=1e-7)
    assert len(make_object_set(str(tmp_path / "meshes"), count=2)) == 2


def test_folder_object_set_sorted_by_file_name_and_scaled(tmp_path: Path) -> None:
    write_stl(tmp_path / "b_box.stl", boxes_to_mesh([[0, 0, 0, 10, 20, 30]]))
    (tmp_path / "a_cube.obj").write_text(OBJ_CUBE)
    (tmp_path / "notes.txt").write_text("not a mesh")
    object_set = make_object_set(str(tmp_path), mesh_scale=0.001)
    assert object_set.names == ("a_cube", "b_box")
    assert object_set.meshes[0].volume == pytest.approx(1e-9)
    assert object_set.meshes[1].volume == pytest.approx(6000e-9)


def test_folder_object_set_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"scene\.objects\.set: .*no \.stl or \.obj files"):
        make_object_set(str(tmp_path))
    write_stl(tmp_path / "one.stl", unit_cube())
    with pytest.raises(ConfigError, match=r"scene\.objects\.count: 2 exceeds the 1 classes"):
        make_object_set(str(tmp_path), count=2)
    with pytest.raises(ConfigError, match=r"scene\.objects\.mesh_scale"):
        make_object_set(str(tmp_path), mesh_scale=0.0)
    (tmp_path / "one.obj").write_text(OBJ_CUBE)
    with pytest.raises(ConfigError, match=r"several mesh files for class\(es\) one"):
        make_object_set(str(tmp_path))
    with pytest.raises(ConfigError, match="does_not_exist"):
        make_object_set(str(tmp_path / "does_not_exist"))


# ------------------------------------------------------------------------------- mesh I/O

OBJ_CUBE = """# unit cube, quads, mixed index styles
o cube
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
vn 0 0 1
f 1 4 3 2
f 5/1/1 6/1/1 7/1/1 8/1/1
f 1//1 2//1 6//1 5//1
f 2 3 7 6
f 3 4 8 7
f -8 -4 -1 -5
"""


def test_binary_stl_round_trip(tmp_path: Path) -> None:
    mesh = teos_mesh("Object_18")
    path = write_stl(tmp_path / "o18.stl", mesh)
    assert path.stat().st_size == 84 + 50 * len(mesh.faces)
    back = read_mesh(path)
    assert back.is_watertight()
    assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)
    np.testing.assert_allclose(back.bounds, mesh.bounds, atol=1e-7)
    stored = np.frombuffer(
        path.read_bytes()[84:], dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]
    )
    np.testing.assert_allclose(stored["n"], mesh.face_normals, atol=1e-6)


def test_ascii_stl_and_binary_starting_with_solid(tmp_path: Path) -> None:
    cube = unit_cube()
    lines = ["solid cube"]
    for tri, normal in zip(cube.triangles, cube.face_normals, strict=True):
        lines += [f"facet normal {normal[0]} {normal[1]} {normal[2]}", "outer loop"]
        lines += [f"  vertex {x:e} {y:e} {z:e}" for x, y, z in tri]
        lines += ["endloop", "endfacet"]
    (tmp_path / "cube.stl").write_text("\n".join([*lines, "endsolid cube"]) + "\n")
    ascii_mesh = read_mesh(tmp_path / "cube.stl")
    assert ascii_mesh.is_watertight() and ascii_mesh.volume == pytest.approx(1.0)
    path = write_stl(tmp_path / "solid.stl", cube)
    path.write_bytes(b"solid but binary".ljust(80) + path.read_bytes()[80:])
    assert read_mesh(path).volume == pytest.approx(1.0)


def test_obj_read_triangulates_polygons(tmp_path: Path) -> None:
    path = tmp_path / "cube.obj"
    path.write_text(OBJ_CUBE)
    mesh = read_mesh(path)
    assert len(mesh.faces) == 12
    assert mesh.is_watertight()
    assert mesh.volume == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("file_name", "content", "message"),
    [
        ("missing.stl", None, "does not exist"),
        ("mesh.ply", b"ply\n", "unsupported type '.ply'"),
        ("short.stl", b"\0" * 80 + np.uint32(3).tobytes() + b"\0" * 60, "not a valid STL"),
        ("empty.stl", b"", "not a valid STL"),
        ("bad.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 zero\n", "bad vertex"),
        ("nofaces.obj", b"v 0 0 0\nv 1 0 0\n", "no faces"),
        ("badindex.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "line 4"),
        ("degenerate.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 2\n", "only degenerate"),
        ("binary.obj", b"\xff\xfe\x00v", "not UTF-8"),
    ],
)
def test_read_mesh_errors_name_the_file(
    tmp_path: Path, file_name: str, content: bytes | None, message: str
) -> None:
    path = tmp_path / file_name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError, match=message) as info:
        read_mesh(path)
    assert file_name in str(info.value)


# ------------------------------------------------------------------------- boxes_to_mesh


def positions_duplicated(mesh: TriangleMesh) -> bool:
    return len(np.unique(mesh.vertices, axis=0)) < len(mesh.vertices)


@pytest.mark.parametrize(
    ("boxes", "volume", "split"),
    [
        pytest.param([[0, 0, 0, 1, 1, 1], [1, 1, 0, 2, 2, 1]], 2.0, True, id="edge-contact"),
        pytest.param([[0, 0, 0, 1, 1, 1], [1, 1, 1, 2, 2, 2]], 2.0, True, id="corner-contact"),
        pytest.param(
            [[0, 0, 0, 2, 2, 1], [0, 0, 2, 2, 2, 3], [0, 0, 1, 1, 1, 2], [1, 1, 1, 2, 2, 2]],
            10.0,
            True,
            id="edge-contact-joined-at-both-ends",
        ),
        pytest.param(
            [
                [x, y, z, x + 1, y + 1, z + 1]
                for x, y, z in itertools.product((0, 1), repeat=3)
                if x + y + z not in (0, 3)
            ],
            6.0,
            False,
            id="two-corner-cavities",
        ),
        pytest.param([[0, 0, 0, 2, 1, 1], [1, 0, 0, 3, 1, 1]], 3.0, False, id="overlap"),
    ],
)
def test_non_manifold_contacts_stay_watertight_and_exact(
    boxes: list[list[float]], volume: float, split: bool
) -> None:
    mesh = boxes_to_mesh(boxes)
    assert mesh.is_watertight()
    assert mesh.volume == pytest.approx(volume, rel=1e-12)
    assert positions_duplicated(mesh) == split


def test_mesh_transforms_keep_orientation() -> None:
    mesh = boxes_to_mesh([[0, 0, 0, 1, 2, 3]])
    mirrored = mesh.transformed(np.diag([1.0, 1.0, -1.0]), [1.0, 2.0, 3.0])
    assert mirrored.is_watertight() and mirrored.volume == pytest.approx(6.0)
    np.testing.assert_allclose(mirrored.bounds, [[1, 2, 0], [2, 4, 3]])
    assert mesh.scaled(0.5).volume == pytest.approx(0.75)
    with pytest.raises(ValueError):
        mesh.scaled(-1.0)
    assert not TriangleMesh(mesh.vertices, mesh.faces[:-1]).is_watertight()
    assert not TriangleMesh(
        mesh.vertices, np.concatenate([mesh.faces[:-1], mesh.faces[-1:, ::-1]])
    ).is_watertight()


def test_boxes_to_mesh_rejects_bad_boxes() -> None:
    for bad in ([], [[0, 0, 0, 1, 1]], [[0, 0, 0, 0, 1, 1]], [[0, 0, 0, np.nan, 1, 1]]):
        with pytest.raises(ValueError):
            boxes_to_mesh(bad)


LATTICE = 4


@st.composite
def lattice_boxes(draw: st.DrawFn) -> list[tuple[int, ...]]:
    boxes = []
    for _ in range(draw(st.integers(1, 6))):
        lo = [draw(st.integers(0, LATTICE - 1)) for _ in range(3)]
        hi = [draw(st.integers(low + 1, LATTICE)) for low in lo]
        boxes.append((*lo, *hi))
    return boxes


@settings(max_examples=80, deadline=None)
@given(boxes=lattice_boxes(), pitch=st.sampled_from([1.0, 0.02, 7.5]))
def test_boxes_to_mesh_property(boxes: list[tuple[int, ...]], pitch: float) -> None:
    voxels = np.zeros((LATTICE,) * 3, dtype=bool)
    for x0, y0, z0, x1, y1, z1 in boxes:
        voxels[x0:x1, y0:y1, z0:z1] = True
    mesh = boxes_to_mesh(np.asarray(boxes, dtype=np.float64) * pitch)
    assert mesh.is_watertight()
    assert mesh.volume == pytest.approx(voxels.sum() * pitch**3, rel=1e-9)
    occupied = np.argwhere(voxels)
    np.testing.assert_allclose(
        mesh.bounds, np.stack([occupied.min(axis=0), occupied.max(axis=0) + 1]) * pitch
    )


@settings(max_examples=60, deadline=None)
@given(bits=st.lists(st.booleans(), min_size=27, max_size=27).filter(any))
def test_boxes_to_mesh_property_unit_voxels(bits: list[bool]) -> None:
    """Unions of unit cubes on a 3x3x3 lattice: dense in edge and corner contacts."""
    voxels = np.array(bits).reshape(3, 3, 3)
    cells = np.argwhere(voxels)
    mesh = boxes_to_mesh(np.concatenate([cells, cells + 1], axis=1))
    assert mesh.is_watertight()
    assert mesh.volume == pytest.approx(float(voxels.sum()), rel=1e-12)
