"""The env with the ecosystem's own clients: gymnasium's make and checker with rendering, RLlib's
env_config, vector envs that hold different objects, presets that folders do not shadow, and an
env rebuilt for an agent from its own folder, refusing a classifier trained on other images."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from nbv.config import load_config
from nbv.env import ENV_ID, NextBestViewEnv
from nbv.errors import ConfigError


def test_rgb_array_frames_pass_the_checker_with_the_render_check(fake_classifier):
    from gymnasium.utils.env_checker import check_env

    cfg = load_config("tiny", ["scene.mode=robot"])
    made = gym.make(
        ENV_ID, config=cfg, classifier=fake_classifier, render_mode="rgb_array", render_size=96
    )
    env = made.unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)  # with its render check: the modes are re-made from the spec
    env.reset(seed=0)
    frame = env.render()
    assert frame is not None and frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    view = env.view_image
    assert view is not None
    idx = np.arange(32) * view.shape[0] // 32  # the inset: the view resized to a third, top left
    assert np.array_equal(frame[2:34, 2:34], view[idx][:, idx])
    assert (frame[-2] != 255).any()  # the probability bars along the bottom
    assert env.metadata["render_fps"] > 0
    env.close()
    quiet = NextBestViewEnv(cfg, classifier=fake_classifier)
    quiet.reset(seed=0)
    assert quiet.render() is None  # render_mode None: nothing
    quiet.close()
    with pytest.raises(ValueError, match="render_mode: invalid value 'human'"):
        NextBestViewEnv(cfg, classifier=fake_classifier, render_mode="human")


def test_spec_names_the_episode_length_and_the_module_form_makes_it(fake_classifier):
    env = gym.make("nbv.env:nbv/NextBestView-v0", config="tiny", classifier=fake_classifier)
    steps = load_config("tiny").env.steps_per_episode
    assert env.spec is not None and env.spec.max_episode_steps == steps
    assert env.unwrapped.spec.max_episode_steps == steps
    env.close()


class _EnvContext(dict):
    """What RLlib passes: the env_config dict, with the worker's and the sub-env's index."""

    worker_index = 2
    vector_index = 1


def test_rllib_passes_its_env_config_as_the_only_argument(fake_classifier):
    env = NextBestViewEnv(_EnvContext(config="tiny", classifier=fake_classifier))
    assert env.cfg.name == "tiny" and env.env_index == 2 * 2**10 + 1
    env.close()
    with pytest.raises(ConfigError, match=r"env_config: unknown key\(s\) 'preset'"):
        NextBestViewEnv({"preset": "tiny"})


def test_the_envs_of_a_vector_hold_different_objects(fake_classifier):
    cfg = load_config("tiny")
    objects = []
    for index in range(3):
        env = NextBestViewEnv(cfg, classifier=fake_classifier, env_index=index)
        firsts = [env.reset(seed=0)[1]["true_class"]]
        firsts.append(env.reset()[1]["true_class"])
        assert env.reset(seed=5)[1]["true_class"] == firsts[0]  # a seeded reset restarts the cycle
        objects.append(firsts)
        env.close()
    assert objects == [[0, 1], [1, 2], [2, 0]]


def test_a_run_folder_named_like_a_preset_does_not_shadow_it(tmp_path: Path, monkeypatch):
    (tmp_path / "quick").mkdir()  # run folders are named after presets
    (tmp_path / "mine.yaml").write_text("extends: tiny\nname: mine\n")
    monkeypatch.chdir(tmp_path)
    assert load_config("quick").name == "quick"
    assert load_config("mine.yaml").name == "mine"
    with pytest.raises(ConfigError, match="neither a YAML file nor a preset"):
        load_config(str(tmp_path))


def test_an_env_made_from_a_run_uses_the_runs_config_and_refuses_other_images(
    tiny_run: Path, tmp_path: Path
):
    env = gym.make(ENV_ID, run=tiny_run)  # no config: the run's own (tiny, 3 classes), not quick
    assert env.unwrapped.cfg.name == "tiny"
    env.reset(seed=0)
    env.close()
    size = load_config("tiny").scene.camera.size_px
    other = 32 if size != 32 else 48
    with pytest.raises(ConfigError, match=rf"size_px: {other} px, .* trained on {size} px images"):
        NextBestViewEnv(run=tiny_run, overrides=[f"scene.camera.size_px={other}"])
    with pytest.raises(ConfigError, match="scene.camera.view: the env renders the full frame"):
        NextBestViewEnv(run=tiny_run, overrides=["scene.camera.view=full"])  # tiny: the hand view
    with pytest.raises(ConfigError, match="scene.objects: 18 objects, but the run's classifier"):
        NextBestViewEnv("quick", run=tiny_run, overrides=[f"scene.camera.size_px={size}"])


def test_an_agent_rebuilds_the_env_it_was_trained_in(tiny_run: Path, tmp_path: Path):
    from nbv.cli import main
    from nbv.env import make_env

    run = tmp_path / "run"
    for sub in ("images", "classifiers"):
        shutil.copytree(tiny_run / sub, run / sub)
    shutil.copy(tiny_run / "config.yaml", run / "config.yaml")
    with pytest.raises(ConfigError, match="agent 'agent4' has no config"):
        make_env(run, agent="agent4")
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 0
    env = make_env(run, agent="agent4")
    stored = load_config(str(run / "agents" / "agent4" / "config.yaml"))
    assert env.cfg == stored and env.cfg.scene.mode == "objects"
    from stable_baselines3 import SAC

    model = SAC.load(run / "agents" / "agent4" / "best_model.zip", env=env, device="cpu")
    obs, _ = env.reset(seed=0)
    model.predict(obs, deterministic=True)
    env.close()
    with pytest.raises(ConfigError, match="config= or agent=, not both"):
        NextBestViewEnv("tiny", run=run, agent="agent4")


def test_sb3_evaluation_on_replayed_starts_gives_one_score(fake_classifier, tmp_path: Path):
    """Without the wrapper the object cycle goes on across evaluate_policy calls, so one
    unchanged policy scores differently; on the saved starts it scores the same."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from nbv.agent.validation import validation_starts
    from nbv.env import ReplayStarts

    cfg = load_config("tiny", ["scene.mode=objects", "agent.val_episodes_per_object=2"])
    starts_file = tmp_path / "starts.npz"
    starts = validation_starts(cfg, 3, starts_file)

    weights = np.random.default_rng(0).normal(size=(8, 7))

    class Fixed:  # a deterministic policy whose actions depend on what it sees
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.tanh(np.asarray(obs) @ weights), None

    plain = Monitor(NextBestViewEnv(cfg, classifier=fake_classifier))
    plain.reset(seed=0)
    a = evaluate_policy(Fixed(), plain, n_eval_episodes=2)[0]
    b = evaluate_policy(Fixed(), plain, n_eval_episodes=2)[0]
    replay = Monitor(ReplayStarts(NextBestViewEnv(cfg, classifier=fake_classifier), starts_file))
    n = replay.get_wrapper_attr("n_starts")
    assert n == len(starts["object"]) == 6
    c = evaluate_policy(Fixed(), replay, n_eval_episodes=n)[0]
    d = evaluate_policy(Fixed(), replay, n_eval_episodes=n)[0]
    assert a != b and c == pytest.approx(d, abs=1e-9)  # the same starts (the order rotates)
    _, info = replay.reset(seed=1)
    assert info["true_class"] == starts["object"][0]
    assert np.allclose(info["commanded_pose"], starts["pose"][0])
    plain.close()
    replay.close()


ZOO_FILE = Path(__file__).resolve().parents[1] / "configs" / "rl_zoo3" / "sac.yml"


def test_the_zoo_hyperparameters_are_the_papers():
    import yaml

    from nbv import paper

    hp = yaml.safe_load(ZOO_FILE.read_text())["nbv/NextBestView-v0"]
    sac = paper.SAC
    assert hp["n_timesteps"] == sac.total_steps and hp["batch_size"] == sac.batch_size
    assert (hp["learning_rate"], hp["gamma"], hp["tau"]) == (sac.lr, sac.gamma, sac.tau)
    assert hp["buffer_size"] == sac.buffer_size
    assert hp["learning_starts"] == sac.learning_starts_per_class * 18
    assert (hp["train_freq"], hp["gradient_steps"]) == (sac.train_freq, sac.gradient_steps)
    assert hp["policy_kwargs"] == f"dict(net_arch={list(sac.net_arch)})"


@pytest.mark.slow
def test_rl_zoo3_trains_and_evaluates_with_the_documented_command(tiny_run: Path, tmp_path: Path):
    """docs/ENV.md's commands (train, enjoy, record_video), shortened: the env's arguments on the command line reach both the
    training and the evaluation env (in the yaml only, rl-zoo3 2.9 drops them for evaluation)."""
    import subprocess
    import sys

    pytest.importorskip("rl_zoo3")
    cmd = [
        *(sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", ENV_ID),
        *("--gym-packages", "nbv.env", "-conf", str(ZOO_FILE), "-f", str(tmp_path / "zoo")),
        *("--env-kwargs", f"run:'{tiny_run}'", "overrides:['env.observation=deployable']"),
        *("-n", "120", "--eval-freq", "60", "--eval-episodes", "2", "--seed", "0"),
        *("-params", "learning_starts:50", "buffer_size:1000", "--device", "cpu"),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert list((tmp_path / "zoo").rglob("*.zip"))
    assert list((tmp_path / "zoo").rglob("evaluations.npz"))  # the evaluation env was built
    # docs/ENV.md's enjoy and record_video commands on that agent
    kwargs = ("--env-kwargs", f"run:'{tiny_run}'", "overrides:['env.observation=deployable']")
    common = ("--algo", "sac", "--env", ENV_ID, "-f", str(tmp_path / "zoo"), "--exp-id", "1")
    enjoy = [
        *(sys.executable, "-m", "rl_zoo3.enjoy", *common, "--gym-packages", "nbv.env"),
        *("-n", "12", "--no-render", *kwargs),
    ]
    out = subprocess.run(enjoy, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "Mean reward" in out.stdout
    pytest.importorskip("moviepy")
    video = [
        *(sys.executable, "-m", "nbv.zoo", "record_video", *common, "-n", "12"),
        *("-o", str(tmp_path / "video"), *kwargs, "render_size:160"),
    ]
    out = subprocess.run(video, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert list((tmp_path / "video").glob("*.mp4"))


def test_nbv_zoo_names_its_scripts():
    """``python -m nbv.zoo`` runs rl-zoo3's scripts with the env registered (record_video has
    no --gym-packages); without a script it says which it runs."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "nbv.zoo"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2
    assert "usage: python -m nbv.zoo {train,enjoy,record_video}" in out.stderr


@pytest.mark.slow
def test_rllib_ppo_trains_on_the_documented_env_id(tiny_run: Path):
    """docs/ENV.md's RLlib snippet, one PPO iteration with one remote env runner: the
    ``module:id`` form imports nbv inside the runner, the env_config reaches the env. Needs
    ``pip install "ray[rllib]"`` (which pins its own gymnasium: use a venv of its own)."""
    pytest.importorskip("ray.rllib")
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig

    steps = load_config("tiny").env.steps_per_episode
    config = (
        PPOConfig()
        .environment(env="nbv.env:nbv/NextBestView-v0", env_config={"run": str(tiny_run)})
        .env_runners(num_env_runners=1, rollout_fragment_length=4 * steps)
        .training(train_batch_size=4 * steps, minibatch_size=2 * steps, num_epochs=1)
    )
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        algo = config.build_algo()
        result = algo.train()
        algo.stop()
    finally:
        ray.shutdown()
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 4 * steps


def test_record_video_writes_an_episode(fake_classifier, tmp_path: Path):
    pytest.importorskip("moviepy")  # gymnasium's RecordVideo needs it: `pip install -e ".[zoo]"`
    from gymnasium.wrappers import RecordVideo

    env = gym.make(
        ENV_ID, config="tiny", classifier=fake_classifier, render_mode="rgb_array", render_size=64
    )
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: e == 0)
    env.reset(seed=0)
    for _ in range(load_config("tiny").env.steps_per_episode):
        env.step(env.action_space.sample())
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_sb3_contrib_trains_on_the_env(fake_classifier):
    sb3_contrib = pytest.importorskip("sb3_contrib")  # `pip install -e ".[zoo]"` brings it

    env = NextBestViewEnv(
        load_config("tiny", ["env.observation=deployable"]), classifier=fake_classifier
    )
    model = sb3_contrib.TQC("MlpPolicy", env, learning_starts=20, batch_size=16, seed=0)
    model.learn(40)
    assert model.num_timesteps == 40
    env.close()
