"""The TEOS L1 shapes (18 objects, 18 distractors) and the object sets a scene can hold.

The shapes come from the package's own ``teos_l1.json`` (boxes in mm, written by
``tools/make_teos_definitions.py``), so no mesh files have to be shipped or downloaded: every
mesh is built exactly from its boxes. Meshes are returned in metres (the original files are
millimetre STLs that the paper's code loads with mesh_scale 0.001).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nbv.errors import ConfigError, DataError
from nbv.objects.mesh import TriangleMesh, boxes_to_mesh, read_mesh, write_stl

if TYPE_CHECKING:
    from nbv.config import ObjectsConfig

__all__ = [
    "DEFAULT_COLOUR_RGBA",
    "FRAMES",
    "OBJECT_SETS",
    "ObjectSet",
    "class_names",
    "export_object_set",
    "make_object_set",
    "teos_boxes_mm",
    "teos_mesh",
    "teos_mesh_transform_mm",
]

OBJECT_SETS = ("objects", "distractors", "complete")
FRAMES = ("original", "common")
DEFAULT_COLOUR_RGBA = (0.8, 0.8, 0.8, 1.0)  # light grey, like the originals' default material
M_PER_MM = 0.001
_SHAPES_PER_KIND = 18
_MESH_SUFFIXES = (".stl", ".obj")


@functools.lru_cache(maxsize=1)
def _definitions() -> dict[str, Any]:
    """The package's TEOS data, parsed once per process."""
    text = resources.files("nbv.objects").joinpath("teos_l1.json").read_text(encoding="utf-8")
    return json.loads(text)


def class_names(set_name: str) -> list[str]:
    """Class names of a built-in set, in class-index order (complete = objects, then distractors)."""
    objects = [f"Object_{k:02d}" for k in range(1, _SHAPES_PER_KIND + 1)]
    distractors = [f"Distractor_{k:02d}" for k in range(1, _SHAPES_PER_KIND + 1)]
    by_set = {"objects": objects, "distractors": distractors, "complete": objects + distractors}
    if set_name not in by_set:
        raise ConfigError(
            f"scene.objects.set: unknown built-in set {set_name!r}; expected one of {', '.join(OBJECT_SETS)}"
        )
    return list(by_set[set_name])


def _shape(name: str) -> dict[str, Any]:
    shapes = _definitions()["shapes"]
    if name not in shapes:
        raise ConfigError(
            f"unknown TEOS shape {name!r}; expected Object_01..Object_18 or Distractor_01..Distractor_18"
        )
    return shapes[name]


def teos_boxes_mm(name: str) -> np.ndarray:
    """(N, 6) boxes [xmin, ymin, zmin, xmax, ymax, zmax] in mm, common frame, whose union is the shape."""
    boxes = np.asarray(_shape(name)["boxes"], dtype=np.float64)
    boxes.setflags(write=False)
    return boxes


def teos_mesh_transform_mm(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, t_mm) with x_original = R x_common + t: where the original mesh file had the shape."""
    shape = _shape(name)
    return np.asarray(shape["R"], dtype=np.float64), np.asarray(shape["t"], dtype=np.float64)


def teos_mesh(name: str, frame: str = "original") -> TriangleMesh:
    """The exact mesh of a TEOS shape, in metres (cached: the same object on every call).

    frame "original" reproduces the original STL file's own coordinates (vertex-mean centred,
    files 1-5 rotated 180 deg about x), which is where the paper's images put the shape relative
    to the gripper; "common" puts all 36 shapes in one frame (Object_01's), so they line up.
    """
    if frame not in FRAMES:
        raise ConfigError(
            f"scene.objects.frame: {frame!r} is not allowed; expected one of {', '.join(FRAMES)}"
        )
    _shape(name)  # unknown names raise here, not inside the cache
    return _cached_teos_mesh(name, frame)


@functools.cache
def _cached_teos_mesh(name: str, frame: str) -> TriangleMesh:
    """Positional-only cache key, so teos_mesh(n) and teos_mesh(n, "original") share an entry."""
    mesh_mm = boxes_to_mesh(teos_boxes_mm(name))
    if frame == "original":
        rotation, translation_mm = teos_mesh_transform_mm(name)
        mesh_mm = mesh_mm.transformed(rotation, translation_mm)
    return mesh_mm.scaled(M_PER_MM)


@dataclass(frozen=True)
class ObjectSet:
    """The classes a scene can hold: names[i] is class i, meshes[i] its mesh in metres."""

    names: tuple[str, ...]
    meshes: tuple[TriangleMesh, ...]
    source: str

    def __post_init__(self) -> None:
        if len(self.names) != len(self.meshes):
            raise ValueError(f"{len(self.names)} names but {len(self.meshes)} meshes")

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_config(cls, objects: ObjectsConfig) -> ObjectSet:
        """The set ``scene.objects`` names (:func:`make_object_set` with its four keys)."""
        return make_object_set(
            objects.set, count=objects.count, frame=objects.frame, mesh_scale=objects.mesh_scale
        )


def make_object_set(
    set: str, count: int = 0, frame: str = "original", mesh_scale: float = 1.0
) -> ObjectSet:
    """Resolve ``scene.objects``: a built-in TEOS set or a folder with one mesh file per class.

    Built-in sets use ``frame`` and ignore ``mesh_scale`` (they are metres already). A folder's
    .stl/.obj files are classes in file-name order, named by file stem, scaled by ``mesh_scale``
    (metres per file unit) and used in their own frame. ``count`` > 0 keeps the first ``count``.
    The built-in names win over a folder of the same name (use ./objects for such a folder).
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ConfigError(
            f"scene.objects.count: {count!r} is not allowed; expected an integer >= 0 (0 = all classes)"
        )
    if frame not in FRAMES:
        raise ConfigError(
            f"scene.objects.frame: {frame!r} is not allowed; expected one of {', '.join(FRAMES)}"
        )
    if set in OBJECT_SETS:
        names = class_names(set)
        _check_count(count, len(names), set)
        names = names[: count or len(names)]
        meshes = tuple(teos_mesh(name, frame) for name in names)
        return ObjectSet(tuple(names), meshes, f"TEOS L1 {set} (built-in, {frame} frame)")
    files = _mesh_files(set)
    _check_count(count, len(files), set)
    files = files[: count or len(files)]
    if not (np.isfinite(mesh_scale) and mesh_scale > 0):
        raise ConfigError(
            f"scene.objects.mesh_scale: {mesh_scale!r} is not allowed; expected a positive number (metres per mesh unit)"
        )
    meshes = tuple(read_mesh(path).scaled(mesh_scale) for path in files)
    for path, mesh in zip(files, meshes, strict=True):
        if not mesh.is_watertight():
            raise DataError(
                f"mesh file {str(path)!r} is not a closed surface (open or non-manifold edges): it "
                "would render as a zero-thickness shell and its in-view test would be wrong; "
                "close it (e.g. with a mesh repair tool) or leave it out of the folder"
            )
    return ObjectSet(
        tuple(p.stem for p in files),
        meshes,
        f"mesh folder {str(Path(set).resolve())!r} (x{mesh_scale:g} m per unit)",
    )


def _check_count(count: int, available: int, set_name: str) -> None:
    if count > available:
        raise ConfigError(
            f"scene.objects.count: {count} exceeds the {available} classes of set {set_name!r}; "
            f"expected 0 (all) to {available}"
        )


def _mesh_files(folder_name: str) -> list[Path]:
    """The folder's mesh files sorted by name, one class each (stems must be unique)."""
    folder = Path(folder_name).expanduser()
    if not folder.is_dir():
        raise ConfigError(
            f"scene.objects.set: {folder_name!r} is neither a built-in set ({', '.join(OBJECT_SETS)}) "
            "nor an existing folder of .stl/.obj mesh files"
        )
    files = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _MESH_SUFFIXES),
        key=lambda p: p.name,
    )
    if not files:
        raise ConfigError(
            f"scene.objects.set: folder {folder_name!r} holds no .stl or .obj files; expected one mesh file per class"
        )
    stems = [p.stem for p in files]
    duplicates = sorted({s for s in stems if stems.count(s) > 1})
    if duplicates:
        raise ConfigError(
            f"scene.objects.set: folder {folder_name!r} has several mesh files for class(es) "
            f"{', '.join(duplicates)}; expected one file per class"
        )
    return files


def export_object_set(object_set: ObjectSet, out_dir: Path | str) -> list[Path]:
    """Write one binary STL per class, ``<name>.stl``, in metres (e.g. to inspect or hand to
    PyBullet; reading the folder back with mesh_scale 1.0 gives the same set)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        write_stl(out / f"{name}.stl", mesh)
        for name, mesh in zip(object_set.names, object_set.meshes, strict=True)
    ]
