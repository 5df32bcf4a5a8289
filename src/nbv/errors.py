"""Errors that reach the user as one line (the CLI prints them without a traceback)."""

from __future__ import annotations


class NbvError(Exception):
    """A problem the user can fix: bad input, a missing file, an impossible combination.

    The message is one line that names the key or file, the value, and what is allowed.
    """


class ConfigError(NbvError):
    """An invalid configuration key or value."""


class DataError(NbvError):
    """A missing, truncated or corrupted artefact (dataset chunk, checkpoint, ...)."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name when it has none), for a
    one-line error that wraps it."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
