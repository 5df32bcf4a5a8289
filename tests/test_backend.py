"""agent.backend: SBX's SAC beside stable-baselines3's, its model files plain arrays."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from nbv.agent import backend
from nbv.config import load_config
from nbv.errors import ConfigError, DataError

KWARGS = {"learning_starts": 5, "batch_size": 8, "seed": 0, "verbose": 0, "device": "cpu"}


def _cfg(name: str = "sbx", **extra: str):
    return load_config("tiny", [f"agent.backend={name}", *(f"{k}={v}" for k, v in extra.items())])


def _model(name: str = "sbx"):
    cfg = _cfg(name)  # the agent's own net, as sac_kwargs gives it
    kwargs = {**KWARGS, "policy_kwargs": {"net_arch": list(cfg.agent.net_arch)}}
    return backend.make_model(cfg, gym.make("Pendulum-v1"), kwargs)


def test_the_sbx_backend_needs_target_updates_every_step():
    with pytest.raises(ConfigError, match="agent.target_update_interval: invalid value 2"):
        _cfg(**{"agent.target_update_interval": "2"})
    with pytest.raises(ConfigError, match="agent.backend"):
        _cfg("jax")


def test_without_sbx_installed_the_sbx_backend_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "sbx", None)  # import sbx then fails
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[sbx\]"'):
        backend.algo_class("sbx", False)


def test_an_sbx_model_file_is_plain_arrays_that_load_to_the_same_policy(tmp_path: Path):
    pytest.importorskip("sbx")
    model = _model()
    model.learn(30)
    path = tmp_path / "best_model.zip"
    backend.save_model(model, path)
    assert backend.file_backend(path) == "sbx"
    with np.load(path, allow_pickle=False) as z:  # readable without pickle
        assert all(z[k].dtype != object for k in z.files)
        assert int(z["count/num_timesteps"]) == 30
    env = gym.make("Pendulum-v1")
    loaded = backend.load_policy(path, _cfg(), env, "retrain it")
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    a, _ = model.predict(obs, deterministic=True)
    b, _ = loaded.predict(obs, deterministic=True)
    assert np.array_equal(a, b)
    # a fresh model differs (the test can fail), and init_from takes the weights only
    fresh = _model()
    assert not np.array_equal(fresh.predict(obs, deterministic=True)[0], a)
    backend.initialise_from(fresh, path, "retrain it")
    assert np.array_equal(fresh.predict(obs, deterministic=True)[0], a)
    assert fresh.num_timesteps == 0


@pytest.mark.parametrize("name", ["sb3", "sbx"])
def test_init_from_starts_the_entropy_coefficient_again_with_either_backend(
    tmp_path: Path, name: str
):
    """agent5 starts from agent4's networks and optimiser states, and with the entropy
    coefficient at its initial value, as SB3's set_parameters does: the two backends fine-tune
    alike (SBX's agents kept agent4's coefficient until 2026-12-21); agent.init_ent_coef=keep
    takes the learnt value with either."""
    pytest.importorskip("sbx" if name == "sbx" else "stable_baselines3")

    def coefficient(m):  # log of the entropy coefficient, and its optimiser's step count
        if name == "sb3":
            return float(m.log_ent_coef.item()), int(
                m.ent_coef_optimizer.state_dict()["state"][0]["step"]
            )
        return float(m.ent_coef_state.params["log_ent_coef"]), int(
            m.ent_coef_state.opt_state[0].count
        )

    trained = _model(name)
    trained.learn(60)
    assert coefficient(trained)[0] != 0.0  # it learnt one (the test can fail)
    backend.save_model(trained, tmp_path / "best_model.zip")
    fresh = _model(name)
    backend.initialise_from(fresh, tmp_path / "best_model.zip", "retrain it")
    assert coefficient(fresh) == (0.0, coefficient(trained)[1])
    kept = _model(name)  # agent.init_ent_coef=keep: the learnt value
    backend.initialise_from(kept, tmp_path / "best_model.zip", "retrain it", keep_ent_coef=True)
    assert coefficient(kept) == coefficient(trained)


def test_damaged_or_foreign_sbx_files_are_one_line_errors(tmp_path: Path):
    pytest.importorskip("sbx")
    model = _model()
    path = tmp_path / "model.zip"
    backend.save_model(model, path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    # a pickled object where an array was: np.load refuses it, no code runs
    crafted = {**arrays, "actor/params/params/Dense_0/kernel": np.array([object()], dtype=object)}
    np.savez(tmp_path / "crafted.npz", **crafted)
    with pytest.raises(DataError, match="cannot be read.*retrain it"):
        backend.load_policy(tmp_path / "crafted.npz", _cfg(), gym.make("Pendulum-v1"), "retrain it")
    # weights of another network size
    other = {k: v for k, v in arrays.items() if "Dense_0" not in k}
    np.savez(tmp_path / "other.npz", **other)
    with pytest.raises(DataError, match="does not fit this agent"):
        backend.load_policy(tmp_path / "other.npz", _cfg(), gym.make("Pendulum-v1"), "retrain it")
    # an agent of the other backend cannot start this one, nor resume it
    sb3 = _model("sb3")
    backend.save_model(sb3, tmp_path / "sb3.zip")
    assert backend.file_backend(tmp_path / "sb3.zip") == "sb3"
    with pytest.raises(DataError, match="agent.backend=sb3, not sbx"):
        backend.initialise_from(model, tmp_path / "sb3.zip", "retrain it")
    with pytest.raises(DataError, match="agent.backend=sb3, not sbx"):
        backend.load_for_training(
            _cfg(), tmp_path / "sb3.zip", gym.make("Pendulum-v1"), dict(KWARGS), "delete it"
        )


def test_updates_stay_one_per_env_step_with_several_envs(tmp_path: Path):
    """The paper's one update per transition: with n_envs envs a call collects n_envs
    transitions, so it makes n_envs x agent.gradient_steps updates."""
    from nbv.agent.sac import sac_kwargs

    for n, per_step, expected in ((1, 1, 1), (2, 1, 2), (2, 3, 6)):
        cfg = load_config("tiny", [f"agent.n_envs={n}", f"agent.gradient_steps={per_step}"])
        assert sac_kwargs(cfg, 3, tmp_path)["gradient_steps"] == expected


@pytest.mark.parametrize(
    ("name", "algorithm"),
    [("sb3", "tqc"), ("sb3", "crossq"), ("sbx", "tqc"), ("sbx", "crossq")],
)
def test_tqc_and_crossq_files_load_to_the_same_policy_and_know_their_algorithm(
    tmp_path: Path, name: str, algorithm: str
):
    """agent.algorithm: sb3-contrib's (a zip read by the restricted unpickler) and SBX's (plain
    arrays) TQC and CrossQ save, are read back as the same policy, and say which algorithm they
    are; another algorithm's file neither starts nor resumes this one."""
    pytest.importorskip("sbx" if name == "sbx" else "sb3_contrib")
    cfg = _cfg(name, **{"agent.algorithm": algorithm})
    kwargs = {**KWARGS, "policy_kwargs": {"net_arch": list(cfg.agent.net_arch)}}
    model = backend.make_model(cfg, gym.make("Pendulum-v1"), kwargs)
    assert backend.model_algorithm(model) == algorithm
    model.learn(30)
    path = tmp_path / "best_model.zip"
    backend.save_model(model, path)
    assert (backend.file_backend(path), backend.file_algorithm(path, "x")) == (name, algorithm)
    loaded = backend.load_policy(path, _cfg(name), gym.make("Pendulum-v1"), "retrain it")
    assert backend.model_algorithm(loaded) == algorithm  # from the file, not the config's sac
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    a, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], a)
    sac = _model(name)
    with pytest.raises(DataError, match=f"agent.algorithm={algorithm}, not sac"):
        backend.initialise_from(sac, path, "retrain it")
    with pytest.raises(DataError, match=f"agent.algorithm={algorithm}, not sac"):
        backend.load_for_training(
            _cfg(name), path, gym.make("Pendulum-v1"), dict(kwargs), "delete it"
        )


def test_crossq_refuses_target_network_settings_and_a_missing_contrib_is_one_line(monkeypatch):
    with pytest.raises(
        ConfigError, match="agent.tau: invalid value 0.01 with agent.algorithm=crossq"
    ):
        load_config("tiny", ["agent.algorithm=crossq", "agent.tau=0.01"])
    with pytest.raises(ConfigError, match="agent.algorithm"):
        load_config("tiny", ["agent.algorithm=td3"])
    monkeypatch.setitem(sys.modules, "sb3_contrib", None)
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[contrib\]"'):
        backend.algo_class("sb3", False, "tqc")
    assert backend.algo_class("sb3", False, "sac").__name__ == "SAC"  # needs no sb3-contrib
