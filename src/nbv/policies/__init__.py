"""Policies for evaluation: baselines with the SB3 ``predict`` interface."""

from nbv.policies.baselines import (
    BASELINES,
    DESCRIPTIONS,
    KNOWLEDGE,
    Baseline,
    Knowledge,
    knowledge,
)

__all__ = [
    "BASELINES",
    "DESCRIPTIONS",
    "KNOWLEDGE",
    "Baseline",
    "Knowledge",
    "knowledge",
]
