"""Triangle meshes for scene objects: exact box unions, STL/OBJ reading, binary STL writing.

Pure numpy on purpose: the TEOS shapes are unions of axis-aligned boxes, so their meshes can be
built exactly (no tessellation error, no third-party mesh library) and checked exactly (volume,
bounds, watertightness) in the tests.

Non-manifold contacts. Two occupied grid cells that touch only along an edge or at a corner make a
surface that is not a 2-manifold there; welding every coincident vertex would then put four faces
on one edge. :func:`boxes_to_mesh` keeps such contacts apart by giving a grid vertex one copy per
face-connected group of the occupied cells around it (the cells are "6-connected"). In the rare
configuration where that is still not enough (two cells touching along an edge that are joined
around both ends of the edge), the vertices of that edge keep one copy per adjacent cell and
zero-area triangles close the surface between the copies. Geometry stays exact either way.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbv.errors import DataError
from nbv.io import atomic_open

__all__ = ["TriangleMesh", "boxes_to_mesh", "read_mesh", "write_stl"]

_STL_HEADER_BYTES = 80
_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
_MESH_SUFFIXES = (".stl", ".obj")


# ------------------------------------------------------------------------------------ the mesh


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """An indexed triangle mesh; by convention in metres, outward (counter-clockwise) faces.

    The arrays are copied and made read-only, so a mesh can be cached and shared safely.
    ``eq=False``: meshes compare by identity (element-wise array equality has no single truth value).
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64, indices into vertices

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64)
        faces = np.array(self.faces, dtype=np.int64)
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if vertices.size == 0:
            vertices = vertices.reshape(0, 3)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError(f"face indices must lie in [0, {len(vertices)})")
        vertices.setflags(write=False)
        faces.setflags(write=False)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner coordinates of every face."""
        return self.vertices[self.faces]

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit outward normals; zero for zero-area faces."""
        tri = self.triangles
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(cross, axis=1, keepdims=True)
        return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)

    @property
    def volume(self) -> float:
        """Enclosed volume (m^3 for a mesh in metres): sum of signed tetrahedra from the origin.

        Exact for any closed, consistently oriented mesh wherever the origin lies; negative means
        the faces point inward.
        """
        tri = self.triangles
        return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): the axis-aligned bounding box, [min, max] (of the vertices the faces use)."""
        used = self.vertices[np.unique(self.faces)] if self.faces.size else self.vertices
        if len(used) == 0:
            raise ValueError("an empty mesh has no bounds")
        return np.stack([used.min(axis=0), used.max(axis=0)])

    def is_watertight(self) -> bool:
        """Closed and consistently oriented: every undirected edge lies on exactly two faces,
        which traverse it in opposite directions. (Vertices may still be shared by separate fans.)
        """
        return _is_closed_and_oriented(self.faces, len(self.vertices))

    def transformed(
        self,
        rotation: np.ndarray | Sequence[Sequence[float]],
        translation: np.ndarray | Sequence[float],
    ) -> TriangleMesh:
        """x' = R x + t. An improper R (det < 0) also flips the faces so they stay outward."""
        rot = np.asarray(rotation, dtype=np.float64)
        shift = np.asarray(translation, dtype=np.float64)
        if rot.shape != (3, 3) or shift.shape != (3,):
            raise ValueError(f"need R (3, 3) and t (3,), got {rot.shape} and {shift.shape}")
        faces = self.faces if np.linalg.det(rot) > 0 else self.faces[:, ::-1]
        return TriangleMesh(self.vertices @ rot.T + shift, faces)

    def scaled(self, scale: float) -> TriangleMesh:
        """Uniform scale about the origin (e.g. 0.001 for millimetre files)."""
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {scale}")
        return TriangleMesh(self.vertices * float(scale), self.faces)


def _directed_edge_codes(faces: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Each face's three directed edges a->b encoded as a*V+b, and the reversed codes b*V+a."""
    start = faces.reshape(-1)
    end = faces[:, [1, 2, 0]].reshape(-1)
    return start * vertex_count + end, end * vertex_count + start


def _is_closed_and_oriented(faces: np.ndarray, vertex_count: int) -> bool:
    if len(faces) == 0:
        return False
    if np.any(
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    ):
        return False
    forward, backward = _directed_edge_codes(faces, vertex_count)
    forward = np.sort(forward)
    if np.any(forward[1:] == forward[:-1]):
        return False  # a directed edge used twice: inconsistent orientation or > 2 faces
    # Every directed edge has its reverse, exactly once: each undirected edge has two faces.
    return bool(np.array_equal(forward, np.sort(backward)))


# ------------------------------------------------------------------------------ boxes -> mesh


def boxes_to_mesh(boxes: np.ndarray | Sequence[Sequence[float]]) -> TriangleMesh:
    """The exact union of axis-aligned boxes [xmin, ymin, zmin, xmax, ymax, zmax] as a closed,
    outward-oriented, watertight triangle mesh, in the boxes' units.

    Why a grid: the unique box coordinates per axis cut space into cells that are each wholly
    inside or outside the union, so the boundary is exactly the set of cell faces between an
    occupied and an empty cell (two triangles each, no coplanar merging).
    Why a refined grid: every grid coordinate is split into two, an infinitesimal step either
    side, and the union is shrunk by that step. The shrunk solid never has edge or corner contacts,
    so its surface is a 2-manifold; collapsing the step again gives back the exact geometry, and the
    vertex copies that may collapse safely do (see the module docstring).
    """
    box_array = _as_box_array(boxes)
    coords = tuple(np.unique(box_array[:, [axis, axis + 3]]) for axis in range(3))
    occupied = _occupancy(box_array, coords)
    quads = _boundary_quads(_shrink_refined(occupied))
    codes = _vertex_codes(occupied)

    keep = np.zeros(codes.shape, dtype=bool)
    triangles = _triangulate(_vertex_keys(quads, codes, keep))
    pinched = _overshared_edges(triangles)
    if len(pinched):
        # Edge contacts joined around both ends: keep every per-cell copy at their vertices.
        keep[np.unravel_index(np.unique(pinched) // 8, codes.shape)] = True
        triangles = _triangulate(_vertex_keys(quads, codes, keep))
        if len(_overshared_edges(triangles)):
            raise RuntimeError("boxes_to_mesh: could not resolve a non-manifold edge (bug)")

    used, faces = np.unique(triangles, return_inverse=True)
    grid_index = np.unravel_index(used // 8, codes.shape)
    vertices = np.stack([coords[axis][grid_index[axis]] for axis in range(3)], axis=1)
    return TriangleMesh(vertices, faces.reshape(-1, 3))


def _as_box_array(boxes: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    box_array = np.asarray(boxes, dtype=np.float64)
    if box_array.ndim != 2 or box_array.shape[1] != 6 or len(box_array) == 0:
        raise ValueError(f"boxes must have shape (N >= 1, 6), got {box_array.shape}")
    if not np.all(np.isfinite(box_array)):
        raise ValueError("box coordinates must be finite")
    if np.any(box_array[:, :3] >= box_array[:, 3:]):
        raise ValueError("every box needs min < max on all three axes")
    return box_array + 0.0  # -0.0 -> 0.0, so np.unique sees one coordinate


def _occupancy(box_array: np.ndarray, coords: tuple[np.ndarray, ...]) -> np.ndarray:
    """(nx-1, ny-1, nz-1) bool: which grid cells lie inside the union."""
    occupied = np.zeros([len(c) - 1 for c in coords], dtype=bool)
    lo = np.stack([np.searchsorted(coords[a], box_array[:, a]) for a in range(3)], axis=1)
    hi = np.stack([np.searchsorted(coords[a], box_array[:, a + 3]) for a in range(3)], axis=1)
    for (x0, y0, z0), (x1, y1, z1) in zip(lo, hi, strict=True):
        occupied[x0:x1, y0:y1, z0:z1] = True
    return occupied


def _shrink_refined(occupied: np.ndarray) -> np.ndarray:
    """Occupancy of the union shrunk by an infinitesimal step, on the refined grid.

    Along each axis, refined cell 2k is the thin slab around grid coordinate k (it touches grid
    cells k-1 and k) and refined cell 2k+1 is grid cell k minus the slabs. A refined cell is in
    the shrunk solid iff every grid cell it touches is occupied; that AND over a product of index
    sets factorises into one pass per axis.
    """
    refined = np.pad(occupied, 1)
    for axis in range(3):
        m = refined.shape[axis] - 2  # grid cells along this axis
        padded = np.moveaxis(refined, axis, 0)
        out = np.empty((2 * m + 1, *padded.shape[1:]), dtype=bool)
        out[0::2] = padded[:-1] & padded[1:]  # thin slabs at coordinates 0..m
        out[1::2] = padded[1:-1]  # cell interiors 0..m-1
        refined = np.moveaxis(out, 0, axis)
    return refined


def _boundary_quads(solid: np.ndarray) -> np.ndarray:
    """(Q, 4, 3) refined-vertex indices of every face between a solid and an empty cell,
    ordered counter-clockwise seen from outside (so the right-hand normal points outward).
    """
    quads = []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3  # e_b x e_c = +e_axis
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        padded = np.pad(solid, pad)
        below = np.take(padded, np.arange(solid.shape[axis] + 1), axis=axis)
        above = np.take(padded, np.arange(1, solid.shape[axis] + 2), axis=axis)
        # Index along `axis` is the face's vertex plane; along b, c it is the cell (= low corner).
        for mask, order in ((below & ~above, (0, 1, 2, 3)), (~below & above, (3, 2, 1, 0))):
            origin = np.argwhere(mask)
            corners = np.repeat(origin[:, None, :], 4, axis=1)
            offsets = np.array([(0, 0), (1, 0), (1, 1), (0, 1)])[list(order)]
            corners[:, :, b] += offsets[:, 0]
            corners[:, :, c] += offsets[:, 1]
            quads.append(corners)
    return np.concatenate(quads).astype(np.int64)


def _vertex_codes(occupied: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) uint8: bit o = ox + 2 oy + 4 oz is set iff the grid cell at offset o - 1 from
    the grid vertex is occupied (its 8 surrounding cells)."""
    padded = np.pad(occupied, 1)
    n = [s + 1 for s in occupied.shape]
    codes = np.zeros(n, dtype=np.uint8)
    for octant in range(8):
        ox, oy, oz = octant & 1, (octant >> 1) & 1, (octant >> 2) & 1
        cells = padded[ox : ox + n[0], oy : oy + n[1], oz : oz + n[2]]
        codes |= cells.astype(np.uint8) << octant
    return codes


@functools.cache
def _octant_components() -> np.ndarray:
    """(256, 8): for each vertex code, the smallest octant of each occupied octant's
    face-connected group among the 8 cells (-1 for empty octants)."""
    table = np.full((256, 8), -1, dtype=np.int64)
    for code in range(256):
        for start in range(8):
            if not (code >> start) & 1 or table[code, start] >= 0:
                continue
            table[code, start] = start
            stack = [start]
            while stack:
                octant = stack.pop()
                for bit in (1, 2, 4):
                    other = octant ^ bit
                    if (code >> other) & 1 and table[code, other] < 0:
                        table[code, other] = start
                        stack.append(other)
    table.setflags(write=False)
    return table


def _vertex_keys(quads: np.ndarray, codes: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(Q, 4) int64 vertex identities: grid vertex * 8 + representative octant.

    A refined vertex is a grid vertex plus the octant (cell) it leans into. Copies whose cells are
    face-connected around the vertex are welded; at ``keep`` vertices every octant stays apart.
    """
    grid = quads // 2
    bits = quads % 2
    octant = bits[..., 0] + 2 * bits[..., 1] + 4 * bits[..., 2]
    gx, gy, gz = grid[..., 0], grid[..., 1], grid[..., 2]
    label = _octant_components()[codes[gx, gy, gz], octant]
    if np.any(label < 0):
        raise RuntimeError("boxes_to_mesh: a surface vertex leans into an empty cell (bug)")
    label = np.where(keep[gx, gy, gz], octant, label)
    return np.ravel_multi_index((gx, gy, gz), codes.shape) * 8 + label


def _triangulate(quad_keys: np.ndarray) -> np.ndarray:
    """Two triangles per quad; drop those that collapsed (repeated vertex) after welding."""
    tri = np.concatenate([quad_keys[:, [0, 1, 2]], quad_keys[:, [0, 2, 3]]])
    ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 2] != tri[:, 0])
    return tri[ok]


def _overshared_edges(triangles: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges that lie on more than two triangles."""
    edges = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1
    )
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return unique[counts > 2]


# ------------------------------------------------------------------------------------ file I/O


def write_stl(path: Path | str, mesh: TriangleMesh) -> Path:
    """Write a binary STL (float32, with unit face normals), atomically. Returns the path.

    STL stores no units and no connectivity: readers weld coincident vertices again, so the split
    vertices of a non-manifold contact (see the module docstring) are merged on reading.
    """
    path = Path(path)
    records = np.zeros(len(mesh.faces), dtype=_STL_RECORD)
    records["normal"] = mesh.face_normals
    records["vertices"] = mesh.triangles
    header = b"binary STL written by nbv".ljust(_STL_HEADER_BYTES, b" ")
    with atomic_open(path, "wb") as fh:
        fh.write(header)
        fh.write(np.uint32(len(records)).astype("<u4").tobytes())
        fh.write(records.tobytes())
    return path


def read_mesh(path: Path | str) -> TriangleMesh:
    """Read a binary or ASCII STL, or an OBJ (polygons are fan-triangulated), in the file's units.

    Coincident vertices are welded and faces that collapse to a line or point are dropped, so a
    closed file gives a watertight mesh. Raises DataError naming the file if it cannot be used.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _MESH_SUFFIXES:
        raise DataError(
            f"mesh file {str(path)!r} has unsupported type {path.suffix!r}; expected .stl or .obj"
        )
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"mesh file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise DataError(f"mesh file {str(path)!r} cannot be read ({exc.strerror})") from None
    if suffix == ".stl":
        triangles = _read_stl_triangles(data, path)
    else:
        vertices, faces = _read_obj(data, path)
        triangles = vertices[faces]
    return _weld(triangles, path)


def _read_stl_triangles(data: bytes, path: Path) -> np.ndarray:
    """(F, 3, 3) float64 corners from a binary or ASCII STL.

    A binary STL may also start with "solid", so the size check (84 + 50 F bytes) decides first.
    """
    head = _STL_HEADER_BYTES + 4
    count = (
        int(np.frombuffer(data, dtype="<u4", count=1, offset=_STL_HEADER_BYTES)[0])
        if len(data) >= head
        else -1
    )
    expected = head + _STL_RECORD.itemsize * count
    if count >= 0 and len(data) == expected:
        records = np.frombuffer(data, dtype=_STL_RECORD, count=count, offset=head)
        return records["vertices"].astype(np.float64)
    if data.lstrip()[:5].lower() == b"solid":
        return _read_ascii_stl(data, path)
    if count >= 0 and len(data) > expected:
        records = np.frombuffer(data, dtype=_STL_RECORD, count=count, offset=head)
        return records["vertices"].astype(np.float64)
    raise DataError(
        f"mesh file {str(path)!r} is not a valid STL: {len(data)} bytes, but a binary STL with "
        f"{max(count, 0)} triangles needs {max(expected, head)} and it does not start with 'solid' (ASCII)"
    )


_ASCII_VERTEX = re.compile(rb"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", re.MULTILINE | re.IGNORECASE)


def _read_ascii_stl(data: bytes, path: Path) -> np.ndarray:
    try:
        values = [float(v) for match in _ASCII_VERTEX.findall(data) for v in match]
    except ValueError as exc:
        raise DataError(f"mesh file {str(path)!r} (ASCII STL) has a bad vertex: {exc}") from None
    if len(values) % 9:
        raise DataError(
            f"mesh file {str(path)!r} (ASCII STL) has {len(values) // 3} vertices, not a multiple of 3"
        )
    return np.asarray(values, dtype=np.float64).reshape(-1, 3, 3)


def _read_obj(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and fan-triangulated faces (F, 3) from an OBJ's ``v`` and ``f`` lines;
    other statements (vt, vn, groups, materials, lines) do not affect the solid and are ignored.
    """
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(f"mesh file {str(path)!r} is not a text OBJ file (not UTF-8)") from None
    vertices: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                if len(parts) < 4:
                    raise ValueError("a vertex needs x y z")
                vertices.append((float(parts[1]), float(parts[2]), float(parts[3])))
            elif parts[0] == "f":
                if len(parts) < 4:
                    raise ValueError("a face needs at least 3 vertices")
                corners = [_obj_index(token, len(vertices)) for token in parts[1:]]
                faces.extend(
                    (corners[0], corners[i], corners[i + 1]) for i in range(1, len(corners) - 1)
                )
        except ValueError as exc:
            raise DataError(
                f"mesh file {str(path)!r} line {line_number}: {exc}: {line.strip()!r}"
            ) from None
    if not faces:
        raise DataError(f"mesh file {str(path)!r} has no faces ('f' lines)")
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64)


def _obj_index(token: str, defined: int) -> int:
    """'7', '7/1/3', '7//3' -> 0-based vertex index; negative indices count back from the last."""
    index = int(token.split("/", 1)[0])
    resolved = index - 1 if index > 0 else defined + index
    if index == 0 or not 0 <= resolved < defined:
        raise ValueError(
            f"vertex index {index} refers to none of the {defined} vertices defined so far"
        )
    return resolved


def _weld(triangles: np.ndarray, path: Path) -> TriangleMesh:
    """Indexed mesh from triangle soup: coincident corners become one vertex."""
    if len(triangles) == 0:
        raise DataError(f"mesh file {str(path)!r} has no triangles")
    if not np.all(np.isfinite(triangles)):
        raise DataError(f"mesh file {str(path)!r} has non-finite vertex coordinates")
    corners = triangles.reshape(-1, 3) + 0.0  # -0.0 -> 0.0
    vertices, inverse = np.unique(corners, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    faces = faces[
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    ]
    if len(faces) == 0:
        raise DataError(f"mesh file {str(path)!r} has only degenerate triangles")
    return TriangleMesh(vertices, faces)
