"""An agent's validation: the fixed start poses of a scene mode (``agents/val_starts_<mode>.npz``,
also drawn from another seed for the evaluation), the paper's validation episodes on them, and
the blind random views' level on the same starts (the validation curve's reference line)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import ExperimentConfig
from nbv.errors import DataError
from nbv.io import (
    atomic_save_npz,
    atomic_write_json,
)
from nbv.run import AgentFiles
from nbv.seeding import derived_seed, make_rng


def validation_starts(cfg: ExperimentConfig, n_classes: int, path: Path) -> dict[str, np.ndarray]:
    """The fixed list of starts (object, pose), made once and saved at ``path``: the same file for
    every agent of a scene mode, so they are validated (and evaluated) from the same poses. The
    poses depend on the scene and ``cfg.seed`` only, not on the agent."""
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            if out["object"].shape[0] != out["pose"].shape[0] or out["pose"].shape[1:] != (7,):
                raise ValueError("object and pose lists disagree")
            return out
        except Exception as exc:
            raise DataError(
                f"start poses {str(path)!r} are damaged ({type(exc).__name__}); delete the file "
                "and rerun (the same poses are made again from the seed)"
            ) from None
    from nbv.env import NextBestViewEnv

    class _Uniform:
        def predict_proba(self, images: np.ndarray) -> np.ndarray:
            return np.full((len(images), n_classes), 1.0 / n_classes)

    env = NextBestViewEnv(cfg, classifier=_Uniform())
    try:
        env.reset(seed=int(make_rng(cfg.seed, "validation").integers(2**31)))
        objects, poses = [], []
        for k in range(n_classes):
            for _ in range(cfg.agent.val_episodes_per_object):
                env.scene.set_object(k)
                objects.append(k)
                poses.append(env.start_pose())
    finally:
        env.close()
    out = {"object": np.array(objects), "pose": np.array(poses)}
    atomic_save_npz(path, out)
    return out


def run_validation(
    model: Any,
    env: Any,
    starts: dict[str, np.ndarray],
    steps: int,
    fused_after: tuple[int, ...] = (),
) -> dict[str, float]:
    """Paper: for each object, episodes of ``steps`` deterministic actions from the fixed starts;
    the mean confidence difference of the sequence, per object (``cdiff_<k>``) and overall
    (``mean_cdiff``). Also the C_diff of the probabilities fused over the episode after its last
    step (``fused_cdiff``, ``fused_cdiff_<k>``): what the deployable decision would be told.
    ``fused_after``: also that C_diff after each of these action counts, over the objects
    (``fused_cdiff_after_<t>``; an episode that ended before keeps its decision)."""
    from nbv.classifier.metrics import confidence_difference

    def fused_now(info: dict[str, Any]) -> float:
        return float(confidence_difference(info["fused_probabilities"], info["true_class"]))

    n = int(starts["object"].max()) + 1
    per_object: list[list[float]] = [[] for _ in range(n)]
    fused: list[list[float]] = [[] for _ in range(n)]
    after: dict[int, list[list[float]]] = {t: [[] for _ in range(n)] for t in fused_after}
    for obj, pose in zip(starts["object"], starts["pose"], strict=True):
        obs, info = env.reset(options={"object": int(obj), "pose": pose})
        cdiffs = []
        for t in range(1, steps + 1):
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            cdiffs.append(info["cdiff"])
            if t in after:
                after[t][int(obj)].append(fused_now(info))
            if terminated:
                break
        per_object[int(obj)].append(float(np.mean(cdiffs)))
        fused[int(obj)].append(fused_now(info))
        for t in after:  # the action counts this episode did not reach
            if len(after[t][int(obj)]) < len(fused[int(obj)]):
                after[t][int(obj)].append(fused[int(obj)][-1])
    means = [float(np.mean(v)) for v in per_object]
    fused_means = [float(np.mean(v)) for v in fused]
    return {
        "mean_cdiff": float(np.mean(means)),
        **{f"cdiff_{k}": v for k, v in enumerate(means)},
        "fused_cdiff": float(np.mean(fused_means)),
        **{f"fused_cdiff_{k}": v for k, v in enumerate(fused_means)},
        **{
            f"fused_cdiff_after_{t}": float(np.mean([np.mean(v) for v in by_object]))
            for t, by_object in after.items()
        },
    }


def validate_random_views(
    cfg: ExperimentConfig, run: Path, starts: dict[str, np.ndarray], files: AgentFiles
) -> None:
    """The validation of blind random views (``random_blind``, as before the IK-checked
    ``random`` existed, so agents trained before and after draw the same line; seeded from the
    config) on the agent's
    validation starts, in an env of its own so the agent's validation is untouched: the level a
    learned policy has to rise above, drawn on the validation curves."""
    from nbv.env import NextBestViewEnv
    from nbv.policies.baselines import RandomBlind

    env = NextBestViewEnv(cfg, run=run, threads=1)
    try:
        policy = RandomBlind(env, seed=derived_seed(cfg.seed, "validation_random"))
        row = run_validation(policy, env, starts, cfg.agent.val_steps)
    finally:
        env.close()
    atomic_write_json(files.validation_random, row)
