"""The action box: how the position part of an action in [-1, 1]^3 maps to metres and back.

One owner for that scaling: the environment turns actions into poses and poses into its
observation with it, and the baselines and the benchmark turn poses into actions with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbv.geometry import normalize_quat


@dataclass(frozen=True)
class ActionBox:
    """The box ``lo``..``hi`` (world metres) that the action's [-1, 1] position spans."""

    lo: np.ndarray
    hi: np.ndarray

    def to_pose(self, action: np.ndarray) -> np.ndarray:
        """The commanded world pose (7,) of an absolute action: position in the box, the
        quaternion normalised."""
        pos = self.lo + (action[:3] + 1.0) * 0.5 * (self.hi - self.lo)
        return np.concatenate([pos, normalize_quat(action[3:7])])

    def from_pose(self, pose: np.ndarray) -> np.ndarray:
        """The absolute action that commands ``pose`` (inverse of :meth:`to_pose`; a position
        outside the box is clipped to its face)."""
        pos = self.normalise(np.asarray(pose[:3]), limit=1.0)
        return np.concatenate([pos, normalize_quat(pose[3:7])]).astype(np.float32)

    def normalise(self, position: np.ndarray, limit: float = 2.0) -> np.ndarray:
        """A position in box units: -1..1 inside the box, clipped to +-``limit`` (the
        observation allows +-2, for poses the arm reached just outside the box)."""
        return np.clip(2.0 * (position - self.lo) / (self.hi - self.lo) - 1.0, -limit, limit)
