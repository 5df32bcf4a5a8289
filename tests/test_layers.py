"""The layers of docs/ARCHITECTURE.md are the code's: every module has a floor, and no import,
at the top of a module or inside a function, runs up the floors."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "nbv"


def floors() -> dict[str, int]:
    """room (a module or package under nbv, dotted) -> floor, from the layers table of
    docs/ARCHITECTURE.md (rows ``| floor | `room`, `room` | ... |``)."""
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    section = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    out: dict[str, int] = {}
    for line in section.splitlines():
        m = re.match(r"\|\s*(\d+)\s*\|([^|]*)\|", line)
        if m:
            for room in re.findall(r"`([a-z_.]+)`", m.group(2)):
                out[room] = int(m.group(1))
    return out


def room_of(module: str, table: dict[str, int]) -> str | None:
    parts = module.split(".")[1:]
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in table:
            return ".".join(parts[:n])
    return None


def imports(path: Path) -> list[str]:
    """The nbv modules ``path`` imports, anywhere in it (``from nbv import x`` counts as
    ``nbv.x``; the version string as nothing)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("nbv"):
            if node.module == "nbv":
                out += [f"nbv.{a.name}" for a in node.names if a.name != "__version__"]
            else:
                out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.startswith("nbv.")]
    return out


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        name = ".".join(path.relative_to(SRC.parent).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = path
    out.pop("nbv")  # the package's facade (nbv.make_env), above every floor
    return out


def test_every_module_has_a_floor_in_the_architecture_document():
    table = floors()
    assert len(set(table.values())) >= 8, table  # the table was found and read
    missing = [m for m in modules() if room_of(m, table) is None]
    assert not missing, f"modules without a floor in docs/ARCHITECTURE.md: {missing}"


def test_no_import_runs_up_the_floors():
    table = floors()
    up = []
    for module, path in modules().items():
        here = room_of(module, table)
        assert here is not None
        for target in imports(path):
            there = room_of(target, table)
            assert there is not None, f"{module} imports {target}, which has no floor"
            if table[there] > table[here]:
                up.append(f"{module} (floor {table[here]}) -> {target} (floor {table[there]})")
    assert not up, "imports that run up the layers:\n" + "\n".join(up)


def test_the_check_sees_an_import_inside_a_function(tmp_path: Path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    from nbv.cli import main\n    import nbv.study\n")
    assert imports(path) == ["nbv.cli", "nbv.study"]
