"""Scene objects: exact TEOS L1 meshes built from boxes, user mesh folders, STL/OBJ I/O."""

from __future__ import annotations

from nbv.objects.mesh import TriangleMesh, boxes_to_mesh, read_mesh, write_stl
from nbv.objects.teos import (
    DEFAULT_COLOUR_RGBA,
    FRAMES,
    OBJECT_SETS,
    ObjectSet,
    class_names,
    export_object_set,
    make_object_set,
    teos_boxes_mm,
    teos_mesh,
    teos_mesh_transform_mm,
)

__all__ = [
    "DEFAULT_COLOUR_RGBA",
    "FRAMES",
    "OBJECT_SETS",
    "ObjectSet",
    "TriangleMesh",
    "boxes_to_mesh",
    "class_names",
    "export_object_set",
    "make_object_set",
    "read_mesh",
    "teos_boxes_mm",
    "teos_mesh",
    "teos_mesh_transform_mm",
    "write_stl",
]
