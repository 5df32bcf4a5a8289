"""Policies for evaluation: the registry (:mod:`nbv.policies.registry`) and the built-in
baselines, with the SB3 ``predict`` interface."""

from nbv.policies.baselines import Baseline
from nbv.policies.registry import (
    POLICIES,
    Cost,
    Knowledge,
    Policy,
    knowledge,
    policy,
    policy_names,
)

__all__ = [
    "POLICIES",
    "Baseline",
    "Cost",
    "Knowledge",
    "Policy",
    "knowledge",
    "policy",
    "policy_names",
]
