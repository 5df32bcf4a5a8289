"""One PyBullet client per :class:`World`; no global simulator state anywhere in nbv."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import tempfile
from collections.abc import Iterator
from types import ModuleType
from typing import Any

_PYBULLET: ModuleType | None = None


@contextlib.contextmanager
def c_stdout_to_stderr() -> Iterator[None]:
    """Pass what C code prints to stdout (PyBullet's b3Warning/b3Error lines while loading a
    URDF) on to stderr instead, as whole lines, so that stdout stays machine-readable
    (``nbv scene render --info`` prints JSON lines)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile() as captured:
        try:
            os.dup2(captured.fileno(), 1)
            try:
                yield
            finally:
                # flush C stdio while fd 1 still points at the capture (no-op without libc)
                with contextlib.suppress(OSError, AttributeError):
                    ctypes.CDLL(None).fflush(None)
        finally:
            os.dup2(saved, 1)
            os.close(saved)
            captured.seek(0)
            text = captured.read()
            if text:
                sys.stderr.flush()
                os.write(2, text if text.endswith(b"\n") else text + b"\n")


def import_pybullet() -> ModuleType:
    """Import pybullet without its "pybullet build time" line (stdout or stderr, depending on the
    build): on stdout it would corrupt JSON output such as ``nbv scene render --info``, on stderr
    it would add a line to every one-line error message."""
    global _PYBULLET
    if _PYBULLET is not None:
        return _PYBULLET
    if "pybullet" in sys.modules:
        _PYBULLET = sys.modules["pybullet"]
        return _PYBULLET
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        import pybullet

        # flush C stdio while it still points at /dev/null (no-op where libc is not found)
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
        os.close(devnull)
    _PYBULLET = pybullet
    return pybullet


class World:
    """Owns one DIRECT-mode PyBullet client. Gravity is 0: everything is teleported, as in the
    paper (no dynamics). ``close()`` is safe to call twice."""

    def __init__(self) -> None:
        self.p = import_pybullet()
        self.id: int = self.p.connect(self.p.DIRECT)
        if self.id < 0:  # pragma: no cover
            raise RuntimeError("could not start a PyBullet client")
        self.p.setGravity(0, 0, 0, physicsClientId=self.id)

    def call(self, fn: str, *args: Any, **kwargs: Any) -> Any:
        """``world.call("getBasePositionAndOrientation", body)`` with this client's id."""
        return getattr(self.p, fn)(*args, physicsClientId=self.id, **kwargs)

    @property
    def connected(self) -> bool:
        return self.id >= 0 and bool(self.p.isConnected(physicsClientId=self.id))

    def close(self) -> None:
        if self.id >= 0:
            try:  # noqa: SIM105 - a bare try: contextlib may be gone at interpreter exit
                self.p.disconnect(physicsClientId=self.id)
            except Exception:  # already gone
                pass
            self.id = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        # at interpreter exit the module's globals (contextlib) may be gone already: a bare
        # try, so an error that left a world open ends in its own line, not a second traceback
        try:  # noqa: SIM105
            self.close()
        except Exception:
            pass
