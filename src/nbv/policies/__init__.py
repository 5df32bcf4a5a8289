"""Policies for evaluation: baselines with the SB3 ``predict`` interface."""

from nbv.policies.baselines import (
    BASELINES,
    DESCRIPTIONS,
    KNOWLEDGE,
    Baseline,
    Knowledge,
    knowledge,
    pose_to_action,
)

__all__ = [
    "BASELINES",
    "DESCRIPTIONS",
    "KNOWLEDGE",
    "Baseline",
    "Knowledge",
    "knowledge",
    "pose_to_action",
]
