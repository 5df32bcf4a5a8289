"""Run folders: one folder holds everything a study produced, with its resolved config.yaml.

The first command that touches a run folder writes the config; every later command reads it, so a
study cannot silently mix settings. Passing a config that differs from the stored one is an error
that names the first differing key.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from nbv.config import (
    ExperimentConfig,
    deep_merge,
    from_dict,
    load_config,
    load_raw,
    save_config,
    to_dict,
    validate,
    with_overrides,
)
from nbv.errors import ConfigError


def first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else f"{prefix[:-1]}: run has {a!r}, given {b!r}"


def open_run(
    run_dir: Path | str, config: str | None = None, overrides: Iterable[str] = ()
) -> tuple[Path, ExperimentConfig]:
    """Create or reopen a run folder; return it and its config (validated before any work)."""
    run = Path(run_dir)
    stored = run / "config.yaml"
    overrides = list(overrides)
    if stored.exists():
        try:
            data = yaml.safe_load(stored.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{stored}: not valid YAML ({exc})") from None
        cfg = from_dict(ExperimentConfig, data)
        validate(cfg)
        if config is not None or overrides:
            given = load_config(config, overrides) if config else with_overrides(cfg, *overrides)
            validate(given)
            diff = first_difference(to_dict(cfg), to_dict(given))
            if diff:
                raise ConfigError(
                    f"run folder {str(run)!r} was made with another config ({diff}); "
                    "use a new --run folder, or leave out --config/--set"
                )
        return run, cfg
    cfg = load_config(config or "quick", overrides)
    if run.exists() and not run.is_dir():
        raise ConfigError(f"--run {str(run)!r}: exists and is not a folder")
    run.mkdir(parents=True, exist_ok=True)
    save_config(cfg, stored)
    return run, cfg


def discard_if_untouched(run: Path, folder_existed: bool) -> bool:
    """Undo :func:`open_run` of a new run folder that a failed command left with nothing but its
    config.yaml (and empty folders), so the same folder can be used again with another config.
    Returns whether it was undone."""
    files = [p for p in run.rglob("*") if not p.is_dir()] if run.is_dir() else []
    if [p.relative_to(run) for p in files] != [Path("config.yaml")]:
        return False
    files[0].unlink()
    for d in sorted((p for p in run.rglob("*") if p.is_dir()), reverse=True):
        d.rmdir()
    if not folder_existed:
        run.rmdir()
    return True


def overlay(cfg: ExperimentConfig, preset: str) -> ExperimentConfig:
    """``cfg`` with an agent preset (agent1..agent5: classifier, mode, episode length) on top."""
    raw = load_raw(preset)
    raw.pop("name", None)
    new = from_dict(ExperimentConfig, deep_merge(to_dict(cfg), raw))
    validate(new)
    return new
