"""An agent of the study: an agent preset (agent1..agent5) on the run's config, and its
training (``agents/<agent>/``)."""

from __future__ import annotations

from pathlib import Path

from nbv.config import OBSERVATIONS, ExperimentConfig, agent_folder_name, with_overrides
from nbv.errors import ConfigError
from nbv.results import (
    TrainingSummary,
)
from nbv.stages import StageClock, log


def agent_config(
    cfg: ExperimentConfig, agent: str, observation: str | None = None
) -> tuple[str, ExperimentConfig]:
    """The run's config with an agent preset (agent1..agent5) on top, optionally with another
    observation, and for an agent that starts from another's weights ``agent.finetune_steps``
    (when set) as its ``agent.total_steps``; returns the agent's folder name (``agent4`` or
    ``agent4-deployable``)."""
    from nbv.run import overlay

    base, _, suffix = agent.partition("-")
    check_agent_name(base)
    if suffix and suffix not in OBSERVATIONS:
        raise ConfigError(
            f"--agent: invalid value {agent!r} (allowed: agent1..agent5, optionally with "
            f"-{', -'.join(OBSERVATIONS)})"
        )
    observation = observation or suffix or None
    acfg = overlay(cfg, base)
    name = agent_folder_name(base, observation or "", acfg.env.observation)
    if name != base:
        changes = [f"env.observation={observation}"]
        if acfg.agent.init_from:  # agent5 starts from agent4 with the same observation
            init = agent_folder_name(acfg.agent.init_from, observation or "", acfg.env.observation)
            changes.append(f"agent.init_from={init}")
        acfg = with_overrides(acfg, *changes)
    if acfg.agent.init_from and acfg.agent.finetune_steps:  # agent5's own budget
        acfg = with_overrides(acfg, f"agent.total_steps={acfg.agent.finetune_steps}")
    return name, acfg


def train_agent(
    cfg: ExperimentConfig,
    run: Path,
    agent: str,
    observation: str | None = None,
    n_envs: int | None = None,
) -> TrainingSummary:
    """Train one agent; ``n_envs`` (parallel environments) is an execution choice, not part of
    the run's config."""
    from nbv.agent.sac import finished_training, train

    name, acfg = agent_config(cfg, agent, observation)
    if n_envs:
        acfg = with_overrides(acfg, f"agent.n_envs={n_envs}")
    done = finished_training(acfg, run, name) is not None
    with StageClock(run, f"agent_{name}") as clock:
        summary = train(acfg, run, name, log=log)
        if not done:  # a call that found the agent trained adds nothing to the time
            clock.worked()
    return summary


def check_agent_name(name: str) -> None:
    from nbv.config import preset_names

    base = name.split("-")[0]
    if not base.startswith("agent") or base not in preset_names():
        raise ConfigError(
            f"--agent: invalid value {name!r} (allowed: agent1, agent2, agent3, agent4, agent5)"
        )
