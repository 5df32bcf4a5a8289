"""nbv: next-best-view estimation for active object classification."""

from typing import Any

__version__ = "0.1.0"


def make_env(run: Any, agent: str | None = None, **kwargs: Any) -> Any:
    """``nbv.make_env(run, agent="agent5")``: the env that agent was trained in (see
    :func:`nbv.env.factory.make_env`). Imported on use: ``import nbv`` stays light."""
    from nbv.env import make_env as _make_env

    return _make_env(run, agent=agent, **kwargs)
