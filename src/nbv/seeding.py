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
    # stable across processes (unlike hash())
    return int.from_bytes(s.encode()[:16].ljust(16, b"\0"), "little") % 2**63
