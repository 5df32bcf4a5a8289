"""agent.overlap: each gradient step runs while the next env step is computed, one per env step,
and the rest of the training is the serial loop's."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

from nbv.agent.overlap import OverlappedSAC, flush
from nbv.env.vec import OverlappedVecEnv


class Recorder(VecEnvWrapper):
    """Writes "send" and "collect" into ``events`` around the inner env's step."""

    def __init__(self, venv, events: list[str]) -> None:
        super().__init__(venv)
        self.events = events

    def reset(self):
        return self.venv.reset()

    def step_async(self, actions):
        self.events.append("send")
        self.venv.step_async(actions)

    def step_wait(self):
        self.events.append("collect")
        return self.venv.step_wait()


def _model(events: list[str]) -> OverlappedSAC:
    class Logged(OverlappedSAC):
        def flush(self) -> None:  # what learn() has the env run during each step
            if self._deferred is not None:
                events.append("update")
            super().flush()

    vec = OverlappedVecEnv(Recorder(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), events))
    return Logged("MlpPolicy", vec, learning_starts=5, batch_size=8, seed=0, device="cpu")


def test_each_update_runs_between_sending_the_next_step_and_collecting_it():
    events: list[str] = []
    model = _model(events)
    model.learn(20)
    # learning starts after step 5: update t runs while step t+1 is computed
    steps = [i for i, e in enumerate(events) if e == "send"]
    assert len(steps) == 20
    assert "update" not in events[: steps[6]]
    for k in range(6, 20):  # the 7th step on: send, update, collect
        assert events[steps[k] : steps[k] + 3] == ["send", "update", "collect"], k
    # the update of the last step is still deferred; flush runs it: one update per step, as
    # the serial loop makes
    assert model._deferred is not None
    flush(model)
    assert model._deferred is None
    serial = SAC(
        "MlpPolicy",
        DummyVecEnv([lambda: gym.make("Pendulum-v1")]),
        learning_starts=5,
        batch_size=8,
        seed=0,
        device="cpu",
    )
    serial.learn(20)
    assert model._n_updates == serial._n_updates == 15


def test_an_overlapped_model_loads_as_a_plain_sac(tmp_path: Path):
    """best_model.zip and the checkpoints of an overlapped agent are SB3 SAC files: the
    evaluation loads them with SAC.load; the deferred update is not saved."""
    model = _model([])
    model.learn(10)
    assert model._deferred is not None
    model.save(tmp_path / "m.zip")
    plain = SAC.load(tmp_path / "m.zip", device="cpu")
    obs = np.zeros((1, 3), dtype=np.float32)
    a, _ = plain.predict(obs, deterministic=True)
    b, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(a, b)
    again = OverlappedSAC.load(tmp_path / "m.zip", device="cpu")
    assert again._deferred is None


def test_flush_leaves_other_models_alone():
    flush(object())  # nothing to run, no error


@pytest.mark.parametrize("value", ["yes please", "2"])
def test_agent_overlap_must_be_a_boolean(value: str):
    from nbv.config import load_config
    from nbv.errors import ConfigError

    with pytest.raises(ConfigError, match="agent.overlap"):
        load_config("tiny", [f"agent.overlap={value}"])
