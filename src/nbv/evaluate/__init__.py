"""Evaluation: rollouts of policies and baselines, metrics, figures and the report."""
