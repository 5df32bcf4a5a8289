"""Atomic artefact writing: every file appears whole or not at all (temp file + rename)."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, BinaryIO, ClassVar, TypeVar

import numpy as np

from nbv.errors import DataError


def _file_mode() -> int:
    """What ``open()`` would give a new file under this process's umask (mkstemp gives 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


#: errors of the storage, not of the data: a full disk or quota, a read-only or forbidden folder
STORAGE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG)


class StorageError(OSError):
    """The storage failed while one of nbv's atomic writers wrote ``filename`` (a full disk, a
    read-only or forbidden folder): nothing torn is left, and the same command resumes."""


def storage_error(exc: BaseException, path: Path) -> OSError | None:
    """``exc`` as a :class:`StorageError` naming ``path`` when the storage failed while writing it (None:
    another error). Libraries that write themselves report a full disk their own way (torch:
    ``RuntimeError: [enforce fail at inline_container.cc] ... file write failed``): such an
    error while the disk has no space left is a full disk too."""
    if isinstance(exc, StorageError):  # a nested writer's: it names its own file
        return exc
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        return StorageError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path))
    if isinstance(exc, (OSError, RuntimeError)) and "write failed" in str(exc):
        with suppress(OSError):
            st = os.statvfs(path.parent)
            if st.f_bavail * st.f_frsize < 1 << 20:
                return StorageError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    return None


@contextmanager
def atomic_open(path: Path | str, mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``. A
    storage failure (:func:`storage_error`) is raised as an ``OSError`` naming ``path``, after
    the temporary file is removed: nothing torn is left."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise storage_error(exc, path) or exc from None
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, mode) as fh:
            yield fh  # type: ignore[misc]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        error = storage_error(exc, path)
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        if error is not None:
            raise error from None
        raise


@contextmanager
def exclusive(path: Path | str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the block, so that
    processes doing a read-modify-write of one shared file (``timings.json`` under ``nbv
    reproduce --jobs``) lose no update."""
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: Path | str, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_text(
        path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    )


def atomic_write_csv(path: Path | str, rows: list[dict[str, Any]]) -> None:
    """Rows of equal keys as CSV with a header."""
    import csv
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def atomic_save_npy(path: Path | str, array: np.ndarray) -> None:
    with atomic_open(path, "wb") as fh:
        np.save(fh, array, allow_pickle=False)


def atomic_save_npz(path: Path | str, arrays: dict[str, np.ndarray]) -> None:
    with atomic_open(path, "wb") as fh:
        np.savez(fh, allow_pickle=False, **arrays)


def read_npz(path: Path | str, what: str, advice: str = "") -> dict[str, np.ndarray]:
    """Every array of an npz, read without pickle (so loading it cannot run code); a missing
    or damaged file is one :class:`DataError` naming ``what`` and the path, then ``advice``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:
        raise DataError(
            f"{what} {str(path)!r} cannot be read ({type(exc).__name__}: {exc})"
            + (f"; {advice}" if advice else "")
        ) from None


def atomic_save_with(path: Path | str, writer: Callable[[Path], None]) -> None:
    """For libraries that insist on writing to a path themselves (torch, SB3, matplotlib)."""
    path = Path(path)
    # unique per call (two processes on one folder must not share a temp file), same suffix
    # (some writers pick the format by it)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(
            prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent
        )
    except OSError as exc:
        raise storage_error(exc, path) or exc from None
    os.close(fd)
    tmp = Path(name)
    try:
        writer(tmp)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException as exc:
        error = storage_error(exc, path)
        tmp.unlink(missing_ok=True)
        if error is not None:
            raise error from None
        raise


def read_json(path: Path | str, what: str = "file", advice: str = "delete it and rerun") -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{what} {str(path)!r} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{what} {str(path)!r} is corrupted ({exc}); {advice}") from None


def load_npy(path: Path | str, mmap: bool = True) -> np.ndarray:
    path = Path(path)
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(
            f"dataset chunk {str(path)!r} is missing; rerun the same command to regenerate it"
        ) from None
    except (ValueError, OSError, EOFError) as exc:
        raise DataError(
            f"dataset chunk {str(path)!r} is truncated or corrupted ({exc}); delete it and rerun the "
            "same command to regenerate it"
        ) from None


_R = TypeVar("_R", bound="JsonRecord")


class JsonRecord:
    """A stage's result as a dataclass that is one JSON file of the run: ``to_json`` writes it
    atomically, ``load`` reads it back and checks it has exactly the dataclass's fields (those
    with a default may be missing: files written before the field existed), so a damaged or
    foreign file is a one-line :class:`DataError` and not a ``KeyError`` later."""

    #: what the file is, for error messages ("agent training summary")
    WHAT: ClassVar[str] = "run file"

    def to_json(self, path: Path | str) -> None:
        atomic_write_json(path, dataclasses.asdict(self))  # type: ignore[call-overload]

    @classmethod
    def upgrade(cls, data: Any) -> Any:
        """The file's content as this version names it (a record whose format changed
        overrides this)."""
        return data

    @classmethod
    def check(cls, data: dict[str, Any]) -> bool:
        """Whether the fields' values are well formed (a record with nested content overrides
        this; the fields' names are checked by :meth:`load` already)."""
        return True

    @classmethod
    def load(cls: type[_R], path: Path | str, advice: str = "delete it and rerun") -> _R:
        data = cls.upgrade(read_json(path, cls.WHAT, advice))
        fields = dataclasses.fields(cls)  # type: ignore[arg-type]
        needed = {
            f.name
            for f in fields
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        if (
            not isinstance(data, dict)
            or not needed <= set(data)
            or not set(data) <= {f.name for f in fields}
            or not cls.check(data)
        ):
            raise DataError(f"{cls.WHAT} {str(path)!r} is damaged; {advice}")
        return cls(**data)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def safe_name(name: str) -> str:
    """``name`` as one path component: no separators, no ``..``, nothing hidden (for class names
    read from files, which a crafted manifest could make ``../../x``)."""
    import re

    clean = re.sub(r"[^A-Za-z0-9._+-]", "_", name).lstrip(".")
    return clean or "_"


def file_sha256(path: Path | str) -> str:
    """The SHA-256 of a file's bytes (hex): what a result was computed from."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
