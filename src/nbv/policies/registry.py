"""The one registry of policies: each policy is one class that carries its name, what it knows,
its description and its cost model, and is registered by being defined.

``EvalConfig.policies``' default and its check (:mod:`nbv.config`), the evaluation's policy
list, the metrics' description and knowledge, and the report's rows and labels all come from
here, so adding a baseline is one class in one file (``nbv.policies.baselines`` for the
built-in ones; any module imported before the config is read for a user's own)::

    class Stay(Baseline):
        name = "stay"
        description = "stays at the start pose"
        knows = Knowledge(False, False, False)
        cost = Cost(renders="1", ik_checks="0")

        def next_action(self):
            return self.env.box.from_pose(self.start_pose)

This module imports nothing from nbv: the config (below the policies' implementations in the
layers) reads the names from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple


class Knowledge(NamedTuple):
    """What a policy uses to act, beyond its own observations of the views it was shown."""

    label_in_observation: bool  # its observation needs the true class (C_diff, one-hot)
    label_in_choice: bool  # it picks its actions with the true class
    simulator_look_ahead: bool  # it renders poses it does not take

    @property
    def deployable(self) -> bool:
        """Could run on a real arm with an unknown object."""
        return not (self.label_in_observation or self.label_in_choice or self.simulator_look_ahead)


class Cost(NamedTuple):
    """A policy's cost model: what one action costs, as a formula of the evaluation's settings
    (K: ``eval.greedy_candidates``; ``reach_tries``: ``eval.reach_tries``). The measured costs
    per episode are in each evaluation's metrics (renders, classifier calls, IK checks)."""

    renders: str  # renders (each one classifier call) per action
    ik_checks: str  # the arm's reachability checks per action (no render, no classifier)


@dataclass(frozen=True)
class EvalContext:
    """What the evaluation stage gives a policy class to build itself (:meth:`Policy.build`)
    and to say what its results depend on (:meth:`Policy.inputs`)."""

    cfg: Any  # the agent's config (ExperimentConfig), eval.* included
    env: Any  # the env a baseline acts in (NextBestViewEnv, absolute poses)
    agent: str  # the agent folder whose evaluation this is
    folder: Path  # eval/<agent>/: a policy may keep what it chose there (fixed_tour/)
    classifier_sha256: str  # the env's classifier checkpoint
    protocol: int  # the evaluation protocol (nbv.stages.evaluation.PROTOCOL)
    validation_starts: Callable[
        [], dict[str, Any]
    ]  # the agents' validation starts (never the test's)
    log: Callable[[str], None]


#: every registered policy by name, in the order they were defined: the agent, then the
#: built-in baselines (nbv.policies.baselines), then any a user's module defines
POLICIES: dict[str, type[Policy]] = {}


class Policy:
    """A registered policy. Subclasses that set ``name`` are registered under it (a second
    class with the same name is an error); the evaluation builds a baseline with
    ``POLICIES[name](env, seed=..., candidates=..., steps=..., reach_tries=...)``."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    knows: ClassVar[Knowledge] = Knowledge(False, False, False)
    cost: ClassVar[Cost] = Cost(renders="1", ik_checks="0")
    #: shown beside the label-free policies in the report's headline although not deployable
    #: (an upper reference)
    reference: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("name")
        if not name:
            return  # an abstract base (no name of its own)
        if name in POLICIES and POLICIES[name].__qualname__ != cls.__qualname__:
            raise ValueError(
                f"policy {name!r} is registered twice ({POLICIES[name].__module__}."
                f"{POLICIES[name].__qualname__} and {cls.__module__}.{cls.__qualname__})"
            )
        if not cls.description:
            raise ValueError(f"policy {name!r} ({cls.__qualname__}) has no description")
        POLICIES[name] = cls

    @classmethod
    def knowledge(cls, observation: str = "deployable") -> Knowledge:
        """What the policy knows (the agent's depends on its ``env.observation``)."""
        return cls.knows

    @classmethod
    def inputs(cls, ctx: EvalContext) -> dict[str, Any]:
        """What this policy's results depend on beyond the classifier, the protocol and the
        agent (stored with its metrics: they are recomputed when any changes)."""
        return {}

    @classmethod
    def build(cls, ctx: EvalContext) -> Any:
        """The policy, ready for :func:`nbv.evaluate.rollout.rollout` in ``ctx.env``."""
        raise NotImplementedError(f"policy {cls.name!r} is not built by the evaluation")


class LearnedAgent(Policy):
    """The trained SAC agent of the evaluation (loaded from its ``best_model``; not built from
    this class)."""

    name = "agent"
    description = "the learned SAC policy"
    cost = Cost(renders="1", ik_checks="0")

    @classmethod
    def knowledge(cls, observation: str = "deployable") -> Knowledge:
        return Knowledge(observation != "deployable", False, False)


def policy_names() -> tuple[str, ...]:
    """The registered policies' names: the default of ``eval.policies`` and what it allows.
    The built-in baselines are registered already: importing this module runs the package's
    ``__init__``, which imports :mod:`nbv.policies.baselines`."""
    return tuple(POLICIES)


def find(name: str) -> type[Policy] | None:
    """The registered class of ``name``, None if there is none (a name of an older run)."""
    return POLICIES.get(name)


def policy(name: str) -> type[Policy]:
    """The registered class of ``name``."""
    found = find(name)
    if found is None:
        raise KeyError(f"no policy {name!r} (registered: {', '.join(POLICIES)})")
    return found


def knowledge(name: str, observation: str = "deployable") -> Knowledge:
    """What policy ``name`` knows; for ``agent``, what its ``env.observation`` contains."""
    return policy(name).knowledge(observation)
