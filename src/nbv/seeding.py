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
    # stable across processes (unlike hash()). A name of up to 16 bytes keeps the word it always
    # had, which depends on its first 8 bytes only (the % 2**63): the names in use differ there
    # (tests/test_config.py checks them). A longer name is its SHA-256, so two long names that
    # share a prefix are two streams, not one
    data = s.encode()
    if len(data) > 16:
        import hashlib

        data = hashlib.sha256(data).digest()[:16]
    return int.from_bytes(data.ljust(16, b"\0"), "little") % 2**63


#: Seeds derived from the run's seed by a fixed offset, by name (kept as they were first drawn,
#: so that every stored result stays the same): ``derived_seed(seed, name, i)`` is
#: ``seed + i * OFFSETS[name]``.
OFFSETS = {
    # the classifiers' training: M(S_objects) 0, M(S_robot) 1, M_pre(S_robot) 2
    "classifier": 1,
    # env i of a vector env (agent.n_envs)
    "vec_env": 1000,
    # the evaluation's start poses: the validation starts' draw from another seed, so the two
    # lists are disjoint (tests/test_protocol.py)
    "evaluation_starts": 7919,
    # the blind random views on the validation starts (the validation curve's reference line)
    "validation_random": 104729,
}


def derived_seed(seed: int, name: str, index: int = 1) -> int:
    """The seed of stream ``name`` (:data:`OFFSETS`), ``index`` (the model, the env) of it."""
    return seed + index * OFFSETS[name]
