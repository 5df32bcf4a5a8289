"""Named random streams from one seed; nothing in nbv uses a global RNG (torch and SB3 are
seeded explicitly where they are used)."""

from __future__ import annotations

import numpy as np


def make_rng(seed: int, *stream: int | str) -> np.random.Generator:
    """An independent generator for one named stream of one seed (e.g. ``make_rng(0, "poses")``)."""
    words = [seed] + [_word(s) for s in stream]
    return np.random.default_rng(np.random.SeedSequence(words))


def _word(s: int | str) -> int:
    if isinstance(s, int):
        return s
    # stable across processes (unlike hash()); a name of up to 16 bytes is its bytes (the
    # streams of every name in use), a longer one its SHA-256, so two long names that share
    # their first 16 bytes are two streams, not one
    data = s.encode()
    if len(data) > 16:
        import hashlib

        data = hashlib.sha256(data).digest()[:16]
    return int.from_bytes(data.ljust(16, b"\0"), "little") % 2**63
