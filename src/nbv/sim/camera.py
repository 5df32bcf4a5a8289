"""A static pinhole camera: intrinsics, extrinsics, TinyRenderer images and a projection test.

Two views of the same camera (``scene.camera.view``): ``full``, its whole frame (the paper's),
and ``hand``, a square window of ``window_m`` metres around the held object's frame, rendered
directly at ``size_px`` with an off-centre projection (glFrustum-style left/right/bottom/top).
Both are the same pinhole looking the same way: the hand view is exactly a crop of the full frame
(resized), so what is "in view" is the window, and the window must lie inside the camera's field
of view. A robot knows where its hand is, so the window needs neither the object's mesh nor its
label.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from nbv.config import CameraConfig
from nbv.errors import ConfigError
from nbv.sim.world import World


class Window(NamedTuple):
    """The part of the image plane a render covers, in tangent space (x/depth, y/depth along
    the camera's right and up axes)."""

    left: float
    right: float
    bottom: float
    top: float


class Frame(NamedTuple):
    rgb: np.ndarray  # (H, W, 3) uint8
    segmentation: np.ndarray | None  # (H, W) int32 body ids (-1 = background), if asked for


def fov_from_focal(focal_px: float, size_px: int) -> float:
    """Vertical field of view (deg) of a pinhole with this focal length at this image size."""
    return math.degrees(2.0 * math.atan(size_px / (2.0 * focal_px)))


class Camera:
    """Pinhole camera at ``eye_m`` looking along ``direction``.

    Renders headless on the CPU (TinyRenderer), white background, no shadows, directly at the
    size the classifier needs (the first implementation rendered 720x720 and resized to 224).
    """

    def __init__(self, world: World, cfg: CameraConfig) -> None:
        self.world = world
        self.cfg = cfg
        self.size_px = cfg.size_px
        self.fov_deg = (
            fov_from_focal(cfg.focal_px, cfg.size_px) if cfg.focal_px > 0 else cfg.fov_deg
        )
        self.eye = np.asarray(cfg.eye_m, dtype=np.float64)
        forward = np.asarray(cfg.direction, dtype=np.float64)
        if not np.linalg.norm(forward) > 1e-9:
            raise ConfigError(
                f"scene.camera.direction: invalid value {list(cfg.direction)} (allowed: a non-zero vector)"
            )
        self.forward = forward / np.linalg.norm(forward)
        up = np.asarray(cfg.up, dtype=np.float64)
        right = np.cross(self.forward, up)
        if not float(np.linalg.norm(right)) > 1e-6 * float(np.linalg.norm(up)):
            raise ConfigError(
                f"scene.camera.up: invalid value {list(cfg.up)} (allowed: a non-zero vector not "
                f"parallel to scene.camera.direction {list(cfg.direction)})"
            )
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.forward)
        p = world.p
        self.view = p.computeViewMatrix(
            self.eye.tolist(), (self.eye + self.forward).tolist(), self.up.tolist()
        )
        t = math.tan(math.radians(self.fov_deg) / 2.0)
        self.field = Window(-t, t, -t, t)  # the physical camera's whole frame
        self.hand = cfg.view == "hand"
        self.window = self.field
        self.projection = p.computeProjectionMatrixFOV(self.fov_deg, 1.0, cfg.near_m, cfg.far_m)
        self.focal_px = self.size_px / (2.0 * t)  # of the full frame

    # ------------------------------------------------------------------ the hand window
    def window_at(self, centre_world: np.ndarray) -> Window:
        """The window a render covers when the held object's frame is at ``centre_world``: the
        full frame in the full view; in the hand view a square of side ``window_m`` at the
        centre's depth, centred on its projection (degenerate behind the camera)."""
        if not self.hand:
            return self.field
        rel = np.asarray(centre_world, dtype=np.float64) - self.eye
        depth = float(rel @ self.forward)
        if depth <= self.cfg.near_m:
            return Window(math.inf, math.inf, math.inf, math.inf)  # nothing is in such a window
        a, b = float(rel @ self.right) / depth, float(rel @ self.up) / depth
        h = self.cfg.window_m / (2.0 * depth)
        return Window(a - h, a + h, b - h, b + h)

    def aim(self, centre_world: np.ndarray) -> None:
        """Centre the hand window on ``centre_world`` (the held object's frame) for the next
        renders; nothing to do in the full view."""
        if not self.hand:
            return
        self.window = w = self.window_at(centre_world)
        if not math.isfinite(w.left):
            w = self.field  # behind the camera: render something harmless; it is out of view
        n = self.cfg.near_m
        self.projection = self.world.p.computeProjectionMatrix(
            w.left * n, w.right * n, w.bottom * n, w.top * n, n, self.cfg.far_m
        )

    def render(self, segmentation: bool = False, size_px: int | None = None) -> Frame:
        """One RGB image (uint8), and the per-pixel body ids when ``segmentation``."""
        p = self.world.p
        size = size_px or self.size_px
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = self.world.call(
            "getCameraImage",
            size,
            size,
            self.view,
            self.projection,
            renderer=p.ER_TINY_RENDERER,
            shadow=0,
            flags=flags,
        )
        rgb = np.ascontiguousarray(
            np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3]
        )
        mask = np.asarray(seg, dtype=np.int32).reshape(size, size) if segmentation else None
        return Frame(rgb, mask)

    def render_field(self, size_px: int) -> np.ndarray:
        """The camera's whole field at ``size_px`` (RGB uint8), whatever the view: a picture for
        people (videos), not for the classifier."""
        saved = self.projection
        self.projection = self.world.p.computeProjectionMatrixFOV(
            self.fov_deg, 1.0, self.cfg.near_m, self.cfg.far_m
        )
        try:
            return self.render(size_px=size_px).rgb
        finally:
            self.projection = saved

    def project(
        self, points_world: np.ndarray, window: Window | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates in the image of ``window`` (default: the current one; u right, v
        down; (0, 0) = the top-left corner) and depth (m)."""
        w = self.window if window is None else window
        rel = np.asarray(points_world, dtype=np.float64) - self.eye
        depth = rel @ self.forward
        x, y = rel @ self.right, rel @ self.up
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.size_px * (x / depth - w.left) / (w.right - w.left)
            v = self.size_px * (w.top - y / depth) / (w.top - w.bottom)
        return np.stack([u, v], axis=-1), depth

    def fully_in_view(
        self, points_world: np.ndarray, centre_world: np.ndarray | None = None
    ) -> bool:
        """Whether every point projects inside the image and between the clipping planes; in
        the hand view, inside the window around ``centre_world`` (default: the window aimed
        at now), which must itself lie inside the camera's field of view.

        With the object's mesh vertices this is exact for "the image border does not cut the
        silhouette" (the silhouette lies inside the convex hull of the projected vertices).
        The first implementation projected only 2 corners of the bounding box.
        """
        w = self.window if centre_world is None else self.window_at(centre_world)
        f = self.field
        if not (
            f.left <= w.left and w.right <= f.right and f.bottom <= w.bottom and w.top <= f.top
        ):
            return False
        uv, depth = self.project(points_world, w)
        inside = (
            (depth > self.cfg.near_m)
            & (depth < self.cfg.far_m)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= self.size_px)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= self.size_px)
        )
        return bool(np.all(inside))
