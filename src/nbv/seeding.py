"""The only place global RNGs are seeded; everything else receives a ``np.random.Generator``."""

from __future__ import annotations

import random

import numpy as np


def make_rng(seed: int, *stream: int | str) -> np.random.Generator:
    """An independent generator for one named stream of one seed (e.g. ``make_rng(0, "poses")``)."""
    words = [seed] + [_word(s) for s in stream]
    return np.random.default_rng(np.random.SeedSequence(words))


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy's legacy global RNG and torch (for libraries that use them)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the legacy global RNG, for libraries that use it
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover
        pass


def _word(s: int | str) -> int:
    if isinstance(s, int):
        return s
    # stable across processes (unlike hash())
    return int.from_bytes(s.encode()[:16].ljust(16, b"\0"), "little") % 2**63
