"""Image sets S_objects and S_robot (paper Sec. IV-A).

The SAME poses for every object and both sets: one IK solve per pose (it does not depend on the
object), then per class one render with the arm (S_robot, with a segmentation mask) and one with the
arm parked out of sight (S_objects, the object alone at the very same pose; its mask also gives the
unoccluded pixel count, so the visible fraction costs nothing extra).

Work is split into chunks of consecutive poses. Each chunk draws its poses from its own random
stream (``seed``, "poses", chunk), so the result does not depend on the number of workers or on
interruptions: a chunk is written atomically (images first, its metadata file last) and a rerun
skips the chunks whose metadata exists. Poses the arm cannot reach, or where the border cuts any
object, are resampled within the chunk and counted.
"""

from __future__ import annotations

import functools
import multiprocessing
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import ExperimentConfig
from nbv.errors import ConfigError, DataError
from nbv.io import (
    atomic_save_npy,
    atomic_save_npz,
    file_sha256,
    load_npy,
)
from nbv.results import ImageSetManifest
from nbv.run import ImageFiles, RunLayout
from nbv.seeding import make_rng

SPLITS = ("train", "val", "test")


def poses_per_chunk(cfg: ExperimentConfig, n_classes: int) -> int:
    return max(1, cfg.dataset.chunk_size // n_classes)


def n_chunks(cfg: ExperimentConfig, n_classes: int) -> int:
    per = poses_per_chunk(cfg, n_classes)
    return (cfg.dataset.poses + per - 1) // per


def split_of_poses(cfg: ExperimentConfig) -> np.ndarray:
    """Split code per pose (0 train, 1 val, 2 test): a seeded permutation, identical for every
    class and both sets, so no pose seen in training appears in testing."""
    n = cfg.dataset.poses
    order = make_rng(cfg.seed, "split").permutation(n)
    n_train = int(round(cfg.dataset.split[0] * n))
    n_val = int(round(cfg.dataset.split[1] * n))
    split = np.empty(n, dtype=np.int8)
    split[order[:n_train]] = 0
    split[order[n_train : n_train + n_val]] = 1
    split[order[n_train + n_val :]] = 2
    return split


# ----------------------------------------------------------------------------- one chunk (worker)
_SCENE: tuple[Any, Any] | None = None  # (the config it was built for, scene)


def _scene_for(cfg: ExperimentConfig) -> Any:
    """One scene (one PyBullet client) per process, built once per scene config."""
    global _SCENE
    key = (cfg.scene, frozenset(cfg.dataset.sets))
    if _SCENE is None or _SCENE[0] != key:
        from nbv.sim.scene import Scene

        if _SCENE is not None:
            _SCENE[1].close()
        mode = "robot" if "robot" in cfg.dataset.sets else "objects"
        _SCENE = (key, Scene(cfg.scene, mode=mode))
    return _SCENE[1]


def generate_chunk(cfg: ExperimentConfig, root: str, chunk: int) -> dict[str, int]:
    """Generate and write one chunk; return its resampling counts (``cfg`` is a frozen
    dataclass: it goes to the workers as it is)."""
    scene = _scene_for(cfg)
    layout = ImageFiles(Path(root))
    n_cls = scene.n_classes
    per = poses_per_chunk(cfg, n_cls)
    first = chunk * per
    count = min(per, cfg.dataset.poses - first)
    rng = make_rng(cfg.seed, "poses", chunk)
    size = cfg.scene.camera.size_px
    imgs = {s: np.empty((count * n_cls, size, size, 3), np.uint8) for s in cfg.dataset.sets}
    commanded = np.empty((count, 7))
    achieved = np.empty((count, 7))
    pos_err = np.empty(count)
    rot_err = np.empty(count)
    visible = np.full(count * n_cls, np.nan, dtype=np.float32)
    stats = {"unreachable": 0, "out_of_view": 0, "occluded": 0}
    for i in range(count):
        for _attempt in range(cfg.dataset.max_resample):
            pose = scene.sample_poses(rng, 1)[0]
            result = scene.move_to(pose, warm_start=False)
            if not result.reachable:
                stats["unreachable"] += 1
                continue
            views = []
            ok = True
            for k in range(n_cls):
                scene.set_object(k)
                if not scene.in_view():
                    stats["out_of_view"] += 1
                    ok = False
                    break
                views.append(scene.render_both())
            if not ok:
                continue
            if min(v[2] for v in views) < cfg.dataset.min_visible_fraction:
                stats["occluded"] += 1
                continue
            break
        else:
            raise ConfigError(
                f"dataset: no usable pose in {cfg.dataset.max_resample} attempts (chunk {chunk}); the arm "
                f"{cfg.scene.arm.model!r} may not reach the action box {list(cfg.scene.box_min_m)}..."
                f"{list(cfg.scene.box_max_m)} or the objects do not fit in the image"
            )
        commanded[i], achieved[i] = result.commanded, result.achieved
        pos_err[i], rot_err[i] = result.position_error_m, result.orientation_error_deg
        for k, (img_rob, img_obj, frac) in enumerate(views):
            j = i * n_cls + k
            if "objects" in imgs:
                imgs["objects"][j] = img_obj
            if "robot" in imgs:
                imgs["robot"][j] = img_rob
            visible[j] = frac
    for s, arr in imgs.items():
        atomic_save_npy(layout.images(s, chunk), arr)
    pose_ids = np.arange(first, first + count)
    # the meta file is written last and holds each image file's checksum: a chunk is finished
    # only when its meta exists and every image file matches it
    hashes = {f"sha256_{s}": np.array(file_sha256(layout.images(s, chunk))) for s in imgs}
    atomic_save_npz(
        layout.meta(chunk),
        dict(
            **hashes,
            pose_id=np.repeat(pose_ids, n_cls),
            label=np.tile(np.arange(n_cls), count),
            commanded=np.repeat(commanded, n_cls, axis=0),
            achieved=np.repeat(achieved, n_cls, axis=0),
            position_error_m=np.repeat(pos_err, n_cls),
            orientation_error_deg=np.repeat(rot_err, n_cls),
            visible_fraction=visible,
            stats=np.array([stats["unreachable"], stats["out_of_view"], stats["occluded"]]),
        ),
    )
    return stats


# ----------------------------------------------------------------------------- driver
def chunk_problem(
    layout: ImageFiles, chunk: int, sets: tuple[str, ...] | None = None
) -> str | None:
    """What is wrong with a chunk (None: finished and intact): its meta file is missing or
    unreadable, or an image file (of ``sets``; default all) is missing or does not match the
    checksum in the meta."""
    path = layout.meta(chunk)
    if not path.exists():
        return f"{path} is missing"
    try:
        with np.load(path, allow_pickle=False) as z:
            # every member read: the zip's CRC of each is checked (a damaged pose_id went
            # unnoticed until export-png read it)
            members = {k: z[k] for k in z.files}
            hashes = {
                k[len("sha256_") :]: str(v) for k, v in members.items() if k.startswith("sha256_")
            }
    except Exception:
        return f"{path} is damaged"
    if not hashes:
        return f"{path} has no checksums (written by an older nbv)"
    for set_name, digest in hashes.items():
        if sets is not None and set_name not in sets:
            continue
        images = layout.images(set_name, chunk)
        if not images.exists():
            return f"{images} is missing"
        if file_sha256(images) != digest:
            return f"{images} does not match its checksum (damaged)"
    return None


def chunk_done(layout: ImageFiles, chunk: int) -> bool:
    return chunk_problem(layout, chunk) is None


def generate_image_sets(
    cfg: ExperimentConfig,
    run: Path,
    progress: Callable[[int, int], None] | None = None,
    workers: int | None = None,
) -> ImageSetManifest:
    """Generate (or finish) the image sets of ``run``; return the manifest."""
    from nbv.objects import ObjectSet

    o = cfg.scene.objects
    names = ObjectSet.from_config(o).names
    layout = RunLayout(run).image_files
    total = n_chunks(cfg, len(names))
    for stale in layout.dir.glob("*/.*.tmp"):  # left by a killed run: never a finished chunk
        stale.unlink(missing_ok=True)
    todo = [c for c in range(total) if not chunk_done(layout, c)]
    started = time.perf_counter()
    n_workers = min(workers or cfg.dataset.workers, max(1, len(todo)))
    done = total - len(todo)
    if progress:
        progress(done, total)
    if todo:
        if n_workers <= 1:
            for c in todo:
                generate_chunk(cfg, str(layout.dir), c)
                done += 1
                if progress:
                    progress(done, total)
        else:
            # a multiprocessing pool, not an executor: leaving the block (an error, Ctrl-C,
            # SIGTERM) terminates the workers at once; a chunk cut short leaves only a
            # temporary file, removed above on the next run
            ctx = multiprocessing.get_context("spawn")
            work = functools.partial(generate_chunk, cfg, str(layout.dir))
            with ctx.Pool(n_workers) as pool:
                for _ in pool.imap_unordered(work, todo):
                    done += 1
                    if progress:
                        progress(done, total)
    stats = np.zeros(3, dtype=np.int64)
    for c in range(total):
        with np.load(layout.meta(c)) as z:
            stats += z["stats"]
    manifest = ImageSetManifest(
        class_names=list(names),
        sets=list(cfg.dataset.sets),
        poses=cfg.dataset.poses,
        size_px=cfg.scene.camera.size_px,
        view=cfg.scene.camera.view,
        window_m=cfg.scene.camera.window_used_m,
        chunks=total,
        poses_per_chunk=poses_per_chunk(cfg, len(names)),
        seed=cfg.seed,
        split_fractions=list(cfg.dataset.split),
        resampled={
            "unreachable": int(stats[0]),
            "out_of_view": int(stats[1]),
            "occluded": int(stats[2]),
        },
        seconds_this_call=round(time.perf_counter() - started, 2),
        workers=n_workers,
    )
    manifest.to_json(layout.manifest)
    return manifest


# ----------------------------------------------------------------------------- reading
class ChunkedImages:
    """Memory-mapped view of one image set across its chunk files: ``images[idx]`` for an index
    array gathers only those images (uint8, N x H x W x 3). ``take(indices)`` is a lazy subset."""

    def __init__(
        self,
        paths: list[Path],
        *,
        _from: ChunkedImages | None = None,
        _index: np.ndarray | None = None,
    ) -> None:
        self.chunks: list[np.ndarray]
        self.offsets: np.ndarray
        if _from is not None:
            self.chunks, self.offsets = _from.chunks, _from.offsets
        else:
            self.chunks = [load_npy(p) for p in paths]
            self.offsets = np.concatenate([[0], np.cumsum([len(c) for c in self.chunks])]).astype(
                np.int64
            )
            first = self.chunks[0]
            for p, c in zip(paths, self.chunks, strict=True):
                if c.ndim != 4 or c.shape[1:] != first.shape[1:] or c.dtype != np.uint8:
                    raise DataError(
                        f"dataset chunk {str(p)!r} has shape {c.shape} {c.dtype}; delete it and rerun"
                    )
        self.index = (
            np.arange(self.offsets[-1]) if _index is None else np.asarray(_index, dtype=np.int64)
        )
        self.shape = (len(self.index), *self.chunks[0].shape[1:])
        self.ndim = 4
        self.dtype = np.dtype(np.uint8)

    def take(self, indices: np.ndarray) -> ChunkedImages:
        return ChunkedImages([], _from=self, _index=self.index[np.asarray(indices, dtype=np.int64)])

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx: Any) -> np.ndarray:
        rows = np.atleast_1d(self.index[idx])
        chunk = np.searchsorted(self.offsets, rows, side="right") - 1
        out = np.empty((len(rows), *self.shape[1:]), np.uint8)
        for c in np.unique(chunk):
            sel = chunk == c
            out[sel] = self.chunks[c][rows[sel] - self.offsets[c]]
        return out


@dataclass
class ImageSet:
    """One image set of a run with its per-image metadata."""

    name: str
    images: ChunkedImages
    labels: np.ndarray
    split: np.ndarray  # 0 train, 1 val, 2 test (per image)
    meta: dict[str, np.ndarray]
    class_names: list[str]

    def indices(self, split: str) -> np.ndarray:
        return np.flatnonzero(self.split == SPLITS.index(split))


def load_image_set(run: Path, set_name: str, cfg: ExperimentConfig) -> ImageSet:
    layout = RunLayout(run).image_files
    if not layout.manifest.exists():
        raise DataError(
            f"no image sets in {str(run)!r}: run `nbv dataset generate --run {run}` first"
        )
    manifest = ImageSetManifest.load(layout.manifest)
    if set_name not in manifest.sets:
        raise ConfigError(
            f"image set {set_name!r} was not generated in {str(run)!r} (sets: {manifest.sets})"
        )
    total = manifest.chunks
    for c in range(total):
        problem = chunk_problem(layout, c, (set_name,))
        if problem:
            raise DataError(
                f"{problem}: rerun `nbv dataset generate --run {run}` to regenerate that chunk"
            )
    images = ChunkedImages([layout.images(set_name, c) for c in range(total)])
    meta: dict[str, list[np.ndarray]] = {}
    for c in range(total):
        with np.load(layout.meta(c)) as z:
            for k in z.files:
                if k != "stats" and not k.startswith("sha256_"):
                    meta.setdefault(k, []).append(z[k])
    merged = {k: np.concatenate(v) for k, v in meta.items()}
    if len(merged["label"]) != len(images):
        raise DataError(
            f"image set {set_name!r} in {str(run)!r}: images and metadata disagree; delete images/ and rerun"
        )
    split = split_of_poses(cfg)[merged["pose_id"]]
    return ImageSet(set_name, images, merged["label"], split, merged, manifest.class_names)


def export_png(
    run: Path, cfg: ExperimentConfig, out: Path, sets: tuple[str, ...] | None = None
) -> int:
    """Write ``out/<set>/<split>/<class>/pose_XXXXX.png`` (the tree torchvision's ImageFolder reads)."""
    from nbv.imageio import save_png
    from nbv.io import safe_name

    n = 0
    for s in sets or cfg.dataset.sets:
        data = load_image_set(run, s, cfg)
        for j in range(len(data.labels)):
            name = safe_name(data.class_names[data.labels[j]])
            split = SPLITS[data.split[j]]
            save_png(
                out / s / split / name / f"pose_{data.meta['pose_id'][j]:05d}.png",
                data.images[j][0],
            )
            n += 1
    return n
