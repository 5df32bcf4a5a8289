"""Pure numpy geometry: quaternions (PyBullet order x, y, z, w), rotations, poses.

A pose is 7 numbers: position (m, world) then a unit quaternion (x, y, z, w).
"""

from __future__ import annotations

import math

import numpy as np

IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


def normalize_quat(q: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Unit quaternion with w >= 0; a (near-)zero vector becomes the identity, never NaN.

    (The first implementation produced NaN orientations from zero quaternions.)
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape == (4,):  # one quaternion (most calls, in the env's step): the same numbers
        x, y, z, w = q.tolist()
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if not n > eps:
            return IDENTITY_QUAT.copy()
        out = q / n
        return -out if out[3] < 0 else out
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    safe = np.where(n > eps, q / np.maximum(n, eps), IDENTITY_QUAT)
    return np.where(safe[..., 3:4] < 0, -safe, safe)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (rotation b first, then a)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray | float:
    """Angle of the rotation between two orientations, in [0, 180] degrees."""
    a, b = normalize_quat(a), normalize_quat(b)
    if a.shape == b.shape == (4,):  # two quaternions: scalar arithmetic, the same numbers
        ax, ay, az, aw = a.tolist()
        bx, by, bz, bw = b.tolist()
        d = min(max(abs(ax * bx + ay * by + az * bz + aw * bw), 0.0), 1.0)
        # numpy's arccos, not math.acos: libm's differs from it in the last bit
        return float(np.degrees(2.0 * np.arccos(d)))
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    out = np.degrees(2.0 * np.arccos(dot))
    return float(out) if np.ndim(out) == 0 else out


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternion(s)."""
    q = normalize_quat(q)
    if q.shape == (4,):  # one quaternion: scalar arithmetic, the same numbers
        x, y, z, w = q.tolist()
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def axis_angle_to_quat(axis: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(n > 1e-12, axis / np.maximum(n, 1e-12), np.array([1.0, 0.0, 0.0]))
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return normalize_quat(np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1))


def rotvec_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) to quaternion."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    return axis_angle_to_quat(rotvec, np.linalg.norm(rotvec, axis=-1))


def random_quat_uniform(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly distributed rotations (Shoemake 1992)."""
    shape = () if n is None else (n,)
    u1, u2, u3 = (rng.random(shape) for _ in range(3))
    a, b = np.sqrt(1.0 - u1), np.sqrt(u1)
    q = np.stack(
        [
            a * np.sin(2 * np.pi * u2),
            a * np.cos(2 * np.pi * u2),
            b * np.sin(2 * np.pi * u3),
            b * np.cos(2 * np.pi * u3),
        ],
        axis=-1,
    )
    return normalize_quat(q)


def random_quat_paper(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """The released code's sampler: 4 independent U(-1, 1), normalised. Not uniform over SO(3)."""
    shape = (4,) if n is None else (n, 4)
    return normalize_quat(rng.uniform(-1.0, 1.0, size=shape))


def sample_poses(
    rng: np.random.Generator,
    n: int,
    box_lo_m: np.ndarray,
    box_hi_m: np.ndarray,
    sampler: str = "uniform",
) -> np.ndarray:
    """``n`` poses (n, 7): positions uniform in the box [lo, hi] (world, m), random rotations."""
    lo, hi = np.asarray(box_lo_m, dtype=np.float64), np.asarray(box_hi_m, dtype=np.float64)
    pos = lo + (hi - lo) * rng.random((n, 3))
    if sampler == "uniform":
        quat = random_quat_uniform(rng, n)
    elif sampler == "paper":
        quat = random_quat_paper(rng, n)
    else:
        raise ValueError(f"unknown rotation sampler {sampler!r} (allowed: uniform, paper)")
    return np.concatenate([pos, quat], axis=1)


def transform_points(points: np.ndarray, position: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """World coordinates of body-frame points (N, 3) for a body at ``position``, ``quat``."""
    return np.asarray(points) @ quat_to_matrix(quat).T + np.asarray(position)


#: 14 directions on the view sphere: a cube's 6 faces and 8 corners (unit vectors)
VIEW_CELLS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    + [[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)],
    dtype=np.float64,
)
VIEW_CELLS /= np.linalg.norm(VIEW_CELLS, axis=1, keepdims=True)


def view_sphere_coverage(poses: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """Which of the :data:`VIEW_CELLS` the views from ``poses`` (n, 7: object position and
    quaternion) cover: (14,) of 0/1, 1 where the direction from the object to the camera at
    ``eye``, in the object's own frame, is nearest that cell's."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
    to_eye = np.asarray(eye, dtype=np.float64) - poses[:, :3]
    to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True)
    local = np.einsum("nji,nj->ni", quat_to_matrix(poses[:, 3:]), to_eye)  # R^T (eye - p)
    covered = np.zeros(len(VIEW_CELLS))
    covered[np.argmax(local @ VIEW_CELLS.T, axis=1)] = 1.0
    return covered
