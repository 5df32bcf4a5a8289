"""Policies for evaluation: baselines with the SB3 ``predict`` interface."""

from nbv.policies.baselines import BASELINES, DESCRIPTIONS, Baseline, pose_to_action

__all__ = ["BASELINES", "DESCRIPTIONS", "Baseline", "pose_to_action"]
