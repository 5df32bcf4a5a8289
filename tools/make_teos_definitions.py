"""Dev tool: distil ../shared/reference/teos_l1_boxes.json into the package's TEOS L1 shape data.

The package never reads the shared fact sheet at run time; it reads src/nbv/objects/teos_l1.json,
which this script writes: per shape, the axis-aligned boxes whose union is the shape (mm, common
frame) and the rigid transform (x_mesh = R x + t, mm) that puts it where the original STL file had
it. One shape per line keeps the file small and its diffs readable.
Run from the repository root: python tools/make_teos_definitions.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT.parent / "shared" / "reference" / "teos_l1_boxes.json"
DST = ROOT / "src" / "nbv" / "objects" / "teos_l1.json"
SHAPES_PER_KIND = 18


def box_row(box: dict[str, list[float]]) -> list[float]:
    """{"min": [..], "max": [..]} -> [xmin, ymin, zmin, xmax, ymax, zmax], checked non-empty."""
    row = [float(v) for v in (*box["min"], *box["max"])]
    if len(row) != 6 or any(lo >= hi for lo, hi in zip(row[:3], row[3:], strict=True)):
        raise ValueError(f"empty or malformed box {box}")
    return row


def compact_number(value: float) -> int | float:
    """Integral millimetre values are written as ints so the file stays short."""
    return int(value) if float(value).is_integer() else float(value)


def check_rotation(name: str, rotation: list[list[float]]) -> None:
    """The transforms must be proper rotations, or meshes would turn inside out."""
    rows = [[float(v) for v in row] for row in rotation]
    for i in range(3):
        for j in range(3):
            dot = sum(rows[i][k] * rows[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-9:
                raise ValueError(f"{name}: R is not orthonormal: {rotation}")
    a, b, c = rows
    det = (
        a[0] * (b[1] * c[2] - b[2] * c[1])
        - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
    )
    if abs(det - 1.0) > 1e-9:
        raise ValueError(f"{name}: R is not a proper rotation (det {det}): {rotation}")


def shape_entry(
    name: str, boxes: list[dict[str, list[float]]], facts: dict[str, Any]
) -> dict[str, Any]:
    transform = facts["mesh_transforms"][name]
    check_rotation(name, transform["R"])
    rows = [box_row(b) for b in boxes]
    return {
        "boxes": [[compact_number(v) for v in row] for row in rows],
        "R": [[compact_number(v) for v in row] for row in transform["R"]],
        # "+ 0.0" turns the file's -0.0 into 0.0.
        "t": [compact_number(float(v) + 0.0) for v in transform["t"]],
    }


def build(facts: dict[str, Any]) -> dict[str, Any]:
    base = list(facts["base"])
    shapes: dict[str, Any] = {}
    for kind, prefix in (("objects", "Object"), ("distractors", "Distractor")):
        for k in range(1, SHAPES_PER_KIND + 1):
            name = f"{prefix}_{k:02d}"
            shapes[name] = shape_entry(name, base + list(facts[kind][str(k)]), facts)
    return {
        "unit": "mm",
        "source": (
            "TEOS L1 (Solbach & Tsotsos 2021) shapes as exact unions of axis-aligned boxes in a common "
            "frame (Object_01's); R, t (x_mesh = R x + t) reproduce each original STL file's frame "
            "(vertex-mean centred, files 1-5 rotated 180 deg about x). Distilled from the project's "
            "reference fact sheet by tools/make_teos_definitions.py."
        ),
        "shapes": shapes,
    }


def dumps(data: dict[str, Any]) -> str:
    """JSON with one shape per line (valid JSON, read back with json.loads)."""
    head = json.dumps({k: v for k, v in data.items() if k != "shapes"}, separators=(",", ":"))
    lines = [
        f"{json.dumps(name)}:{json.dumps(entry, separators=(',', ':'))}"
        for name, entry in data["shapes"].items()
    ]
    return head[:-1] + ',"shapes":{\n' + ",\n".join(lines) + "\n}}\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=SRC, help="the shared TEOS fact sheet")
    parser.add_argument("--out", type=Path, default=DST, help="the package data file to write")
    args = parser.parse_args()
    data = build(json.loads(args.source.read_text()))
    text = dumps(data)
    if json.loads(text) != data:
        raise RuntimeError("serialised definitions do not round-trip")
    args.out.write_text(text)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes, {len(data['shapes'])} shapes)")


if __name__ == "__main__":
    main()
