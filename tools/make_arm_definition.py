"""Dev tool: distil ../shared/reference/kinova_j2s7s300.json into the package's compact arm data.

The package never reads the shared fact sheet at run time; it reads src/nbv/sim/j2s7s300.json,
which this script writes (numbers only: joint origins, axes, limits, inertials, primitive links).
Run from the repository root: python tools/make_arm_definition.py
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT.parent / "shared" / "reference" / "kinova_j2s7s300.json"
DST = ROOT / "src" / "nbv" / "sim" / "j2s7s300.json"


def main() -> None:
    facts = json.loads(SRC.read_text())
    kin = facts["kinematics"]
    joints = [
        {
            k: j[k]
            for k in (
                "name",
                "type",
                "parent",
                "child",
                "origin_xyz",
                "origin_rpy",
                "axis",
                "lower",
                "upper",
                "effort",
                "velocity",
            )
        }
        for j in kin["joints"]
    ]
    links = {}
    for name, link in kin["links"].items():
        prims = facts["primitive_model"]["links"].get(name, {}).get("primitives", [])
        links[name] = {
            "inertial": link["inertial"],
            "visuals": [p["urdf"] for p in prims],
        }
    out = {
        "name": "j2s7s300",
        "source": "Kinova Gen2 j2s7s300 kinematic chain (Kinova kinova-ros xacro numbers, BSD-3-Clause) with primitive link shapes fitted to the real link meshes (rendered silhouette IoU 0.88-0.94, mean 0.92).",
        "home_joint_angles_rad": facts["home_joint_angles_rad"],
        "colour_rgba": facts["colour_rgba"],
        "ee_link": "j2s7s300_end_effector",
        "finger_joints": [j["name"] for j in kin["joints"] if "finger" in j["name"]],
        "joints": joints,
        "links": links,
    }
    DST.write_text(json.dumps(out, separators=(",", ":")) + "\n")
    print(f"wrote {DST} ({DST.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
