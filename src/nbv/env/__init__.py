"""The next-best-view environment. Importing this package registers ``nbv/NextBestView-v0``."""

from __future__ import annotations

import gymnasium as gym

from nbv.env.factory import make_env
from nbv.env.nbv_env import NextBestViewEnv, compute_reward
from nbv.env.vec import BatchedVecEnv, DeferredClassifier
from nbv.env.wrappers import ReplayStarts

ENV_ID = "nbv/NextBestView-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="nbv.env.nbv_env:NextBestViewEnv")

__all__ = [
    "ENV_ID",
    "BatchedVecEnv",
    "DeferredClassifier",
    "NextBestViewEnv",
    "ReplayStarts",
    "compute_reward",
    "make_env",
]
