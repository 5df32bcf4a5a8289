"""SAC training with the environment step and the gradient step overlapped (``agent.overlap``).

stable-baselines3's off-policy loop is serial: env step t, gradient step t, env step t+1, ...
In robot mode the env step (IK, render, classifier forward: 4-7 ms) and the [64, 64] update
(~6 ms) each keep one core busy, so on two cores the two can run at once:

- :class:`OverlappedSAC` defers each ``train()`` that ``learn()`` asks for instead of running it;
- :class:`nbv.env.vec.OverlappedVecEnv` sends the next actions to its worker processes (``step_async``),
  runs the deferred gradient steps while the workers move, render and classify, then collects
  the step (``step_wait``).

What changes: the action of step t+1 is chosen by the policy *before* gradient step t, one
update older than in the serial loop. Nothing else does: every update samples the same replay
buffer (transition t is stored before its update runs), there is one update per env step, and
the state seen by the callbacks (validation, checkpoints) is the serial loop's at the same step.
A checkpoint runs the deferred update first (:meth:`OverlappedSAC.flush`), so a resumed run
continues as the uninterrupted one. docs/PERFORMANCE.md has the speed; the lab notebook in git (docs/RESULTS.md of 0fe9f6c) how it
learns beside the serial loop.
"""

from __future__ import annotations

from typing import Any

from stable_baselines3 import SAC

from nbv.env.vec import OverlappedVecEnv


class DeferredUpdates:
    """Mixin for an off-policy algorithm of SB3's API (stable-baselines3's SAC, SBX's) whose
    gradient steps run during the next env step (see the module). Its env is an
    :class:`OverlappedVecEnv` (``make_vec_env`` makes one with ``agent.overlap``); each
    ``learn()`` has it run the deferred steps."""

    _deferred: tuple[int, int] | None = None

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        out = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        env = getattr(self, "env", None)
        if isinstance(env, OverlappedVecEnv):
            env.during_step = self.flush
        return out

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.flush()  # at most one deferred call: learn() never asks twice without a step
        self._deferred = (gradient_steps, batch_size)

    def flush(self) -> None:
        """Run the deferred gradient steps now (before a checkpoint, and after ``learn()``)."""
        if self._deferred is not None:
            gradient_steps, batch_size = self._deferred
            self._deferred = None
            super().train(gradient_steps, batch_size)  # type: ignore[misc]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_deferred"]  # type: ignore[misc]


class OverlappedSAC(DeferredUpdates, SAC):
    """stable-baselines3's SAC with its updates deferred (:class:`DeferredUpdates`)."""


_OVERLAPPED: dict[type, type] = {SAC: OverlappedSAC}


def overlapped(algo: type) -> type:
    """``algo`` (an off-policy class of SB3's API, e.g. SBX's SAC) with its updates deferred."""
    if algo not in _OVERLAPPED:
        _OVERLAPPED[algo] = type(f"Overlapped{algo.__name__}", (DeferredUpdates, algo), {})
    return _OVERLAPPED[algo]


def flush(model: Any) -> None:
    """Run ``model``'s deferred gradient steps, if it defers them (any other model: nothing)."""
    if isinstance(model, DeferredUpdates):
        model.flush()
