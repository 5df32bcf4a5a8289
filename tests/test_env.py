"""The next-best-view environment: API checkers, determinism, reward, observations, bad actions."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from nbv.config import load_config
from nbv.env import ENV_ID, NextBestViewEnv, compute_reward


def make(fake_classifier, *overrides: str, preset: str = "tiny") -> NextBestViewEnv:
    return NextBestViewEnv(load_config(preset, list(overrides)), classifier=fake_classifier)


@pytest.mark.parametrize("observation", ["paper", "paper_code", "deployable", "deployable+"])
@pytest.mark.parametrize("mode", ["objects", "robot"])
def test_gymnasium_and_sb3_checkers_pass_without_warnings(fake_classifier, observation, mode):
    """``deployable+``: with the step features, the refusal-closest move, the fused reward and
    the view memory."""
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    extra = [
        "env.step_features=true",
        "env.unreachable=closest",
        "env.reward=fused_gain",
        "env.view_memory=true",
    ]
    env = make(
        fake_classifier,
        f"env.observation={observation.rstrip('+')}",
        f"scene.mode={mode}",
        *(extra if observation.endswith("+") else []),
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            gym_check(env, skip_render_check=True)
            sb3_check(env, warn=True)
    finally:
        env.close()


def test_registered_and_made_with_config_kwargs(fake_classifier):
    env = gym.make(ENV_ID, config=load_config("tiny"), classifier=fake_classifier)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.close()


def test_reset_with_the_same_seed_gives_the_same_episode(fake_classifier):
    env = make(fake_classifier, "scene.mode=robot")
    rollouts = []
    for _ in range(2):
        obs, info = env.reset(seed=7)
        seq = [obs]
        for a in np.random.default_rng(1).uniform(-1, 1, (4, 7)):
            obs, r, *_, info = env.step(a)
            seq.append(np.append(obs, r))
        rollouts.append(np.concatenate(seq))
    assert np.array_equal(rollouts[0], rollouts[1])
    obs2, _ = env.reset(seed=8)
    assert not np.array_equal(obs2, rollouts[0][: len(obs2)])
    env.close()


def test_info_and_episode_structure(fake_classifier):
    env = make(fake_classifier, "env.steps_per_episode=3", "scene.mode=objects")
    _, info = env.reset(seed=0)
    for key in (
        "true_class",
        "predicted_class",
        "probabilities",
        "cdiff",
        "achieved_pose",
        "position_error_m",
        "in_view",
    ):
        assert key in info
    assert "visible_fraction" not in info  # off by default: it costs a second render
    assert info["step"] == 0
    rewards, truncs, infos = [], [], []
    for _ in range(3):
        _, r, term, trunc, info = env.step(env.action_space.sample())
        rewards.append(r)
        truncs.append(trunc)
        infos.append(info)
        assert not term
        assert set(info["reward_terms"]) == {"cdiff", "out_of_view", "unreachable"}
    assert truncs == [False, False, True]
    # ours (docs/ENV.md): the C_diff term is 0 on the first step as in the released code, but
    # the out-of-view penalty (-10) still applies to it; later steps 10 * C_diff of the view
    assert rewards[0] == (0.0 if infos[0]["in_view"] else -10.0)
    assert infos[0]["reward_terms"]["cdiff"] == 0.0
    for r, info in zip(rewards[1:], infos[1:], strict=True):
        assert r == pytest.approx(10.0 * info["cdiff"] if info["in_view"] else -10.0)
    # objects are cycled ascending
    seen = [env.reset()[1]["true_class"] for _ in range(4)]
    assert seen == [1, 2, 0, 1]
    env.close()


def test_visible_fraction_is_reported_when_asked(fake_classifier):
    env = make(fake_classifier, "env.visible_fraction=true")
    _, info = env.reset(seed=0)
    assert 0.0 < info["visible_fraction"] <= 1.0  # start poses are in view
    env.close()


def test_step_refuses_poses_without_restarts_by_default(fake_classifier, monkeypatch):
    env = make(fake_classifier)
    env.reset(seed=0)
    seen = []
    real = env.scene.arm.move_to

    def spy(pose, warm_start=True, restarts=None):
        seen.append(restarts)
        return real(pose, warm_start, restarts)

    monkeypatch.setattr(env.scene.arm, "move_to", spy)
    for _ in range(20):
        env.step(env.action_space.sample())
    assert seen and set(seen) == {0}
    env.close()


def test_confidence_threshold_terminates(fake_classifier):
    env = make(fake_classifier, "env.confidence_threshold=0.0001", "scene.mode=objects")
    env.reset(seed=0)
    _, _, terminated, _, _ = env.step(np.zeros(7))
    assert terminated
    env.close()


def test_bad_actions(fake_classifier):
    env = make(fake_classifier, "scene.mode=objects")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.nan, 0, 0, 0, 0, 0, 1]))
    with pytest.raises(ValueError, match="7 numbers"):
        env.step(np.zeros(3))
    _, _, _, _, info = env.step(np.array([5.0, -3, 0, 0, 0, 0, 1]))
    assert info["action_clipped"] == 2
    _, _, _, _, info = env.step(np.zeros(7))  # zero quaternion -> identity, no NaN
    assert np.all(np.isfinite(info["achieved_pose"]))
    env.close()


def test_unreachable_pose_is_penalised_and_flagged(fake_classifier):
    env = make(fake_classifier, "scene.mode=robot")
    env.reset(seed=0)
    # far corner of the box with the approach axis pointing back at the robot: not reachable
    from nbv.geometry import axis_angle_to_quat

    q = axis_angle_to_quat(np.array([0.0, 1.0, 0.0]), -np.pi / 2)
    _, r, _, _, info = env.step(np.concatenate([[1.0, 1.0, 1.0], q]))
    assert not info["reachable"]
    assert r == env.cfg.env.unreachable_penalty
    env.close()


def test_deployable_observation_has_no_label(fake_classifier):
    env = make(fake_classifier, "env.observation=deployable", "scene.mode=objects")
    obs, info = env.reset(seed=0)
    assert np.allclose(obs[7:], info["probabilities"], atol=1e-6)
    assert obs.shape == (7 + env.n_classes,)
    env.close()


@pytest.mark.parametrize(
    ("cdiff", "first", "in_view", "reachable", "expected"),
    [
        (0.5, False, True, True, 5.0),
        (0.5, True, True, True, 0.0),
        (-0.2, False, True, True, -2.0),
        (0.5, False, False, True, -10.0),
        (0.5, False, True, False, -10.0),
    ],
)
def test_reward_table(cdiff, first, in_view, reachable, expected):
    cfg = load_config("tiny").env
    reward, terms = compute_reward(cdiff, first, in_view, reachable, cfg)
    assert reward == pytest.approx(expected)
    assert sum(terms.values()) == pytest.approx(reward)
    fused = load_config("tiny", ["env.reward=fused_gain"]).env
    gain, terms = compute_reward(cdiff, first, in_view, reachable, fused, fused_gain=0.3)
    assert gain == pytest.approx(3.0 if expected >= -2.0 else expected)  # the first step counts
    assert set(terms) == {"fused_gain", "out_of_view", "unreachable"}


UNREACHABLE = [
    1.0,
    1.0,
    1.0,
    0.0,
    -np.sqrt(0.5),
    0.0,
    np.sqrt(0.5),
]  # approach axis back at the arm


def test_step_features_change_what_a_refused_step_shows(fake_classifier):
    """Without them a refused step repeats the observation exactly (so a deterministic policy
    repeats its refused action); with them the agent sees the refusal, the pose it asked for and
    the time left."""
    for features in (False, True):
        env = make(fake_classifier, "scene.mode=robot", f"env.step_features={features}")
        obs0, info0 = env.reset(seed=0)
        obs1, _, _, _, info1 = env.step(np.array(UNREACHABLE))
        assert info1["refused"] and not info1["reachable"]
        if not features:
            assert np.array_equal(obs0, obs1) and obs0.shape == (8,)
            continue
        assert obs0.shape == (8 + 9,) and env.observation_space.contains(obs1)
        flag, commanded, left = obs1[8], obs1[9:16], obs1[16]
        assert obs0[8] == 0.0 and flag == 1.0
        assert np.allclose(
            obs0[9:16],
            np.concatenate(
                [env.box.normalise(info0["commanded_pose"][:3]), info0["commanded_pose"][3:]]
            ),
            atol=1e-6,
        )
        assert np.allclose(commanded[:3], env.box.normalise(info1["commanded_pose"][:3]), atol=1e-6)
        assert np.allclose(commanded[:3], 1.0, atol=1e-6)  # the far corner that was asked for
        assert obs0[16] == 1.0 and left == pytest.approx(1 - 1 / env.cfg.env.steps_per_episode)
        assert np.array_equal(obs1[:8], obs0[:8])  # the pose and C_diff are those of the old view
        env.close()


def test_view_memory_marks_the_cells_of_the_fused_views(fake_classifier):
    """The 14 cells are 0/1, the start view covers one, a new view seen from another side of
    the object adds its cell, and a refused step (no new view) adds none."""
    from nbv.geometry import VIEW_CELLS, view_sphere_coverage

    env = make(fake_classifier, "scene.mode=objects", "env.view_memory=true")
    obs, info = env.reset(seed=0)
    memory = obs[-len(VIEW_CELLS) :]
    assert env.observation_space.contains(obs) and memory.sum() == 1.0
    for _ in range(4):
        obs, _, _, _, info = env.step(env.action_space.sample())
    memory = obs[-len(VIEW_CELLS) :]
    assert set(np.unique(memory)) <= {0.0, 1.0} and memory.sum() >= 2
    env.close()
    env = make(fake_classifier, "scene.mode=robot", "env.view_memory=true")
    obs0, _ = env.reset(seed=0)
    obs1, _, _, _, info = env.step(np.array(UNREACHABLE))
    assert info["refused"] and np.array_equal(obs1[-14:], obs0[-14:])
    env.close()
    # a pose's cell is the one facing the camera in the object's frame
    eye = np.array([0.0, 0.0, 1.0])
    ident = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # the camera above, along +z
    assert np.array_equal(view_sphere_coverage(ident, eye), np.eye(14)[4])
    half_turn = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # turned 180 degrees about x
    assert np.array_equal(view_sphere_coverage(half_turn, eye), np.eye(14)[5])
    both = view_sphere_coverage(np.stack([ident, half_turn, ident]), eye)
    assert np.array_equal(both, np.eye(14)[4] + np.eye(14)[5])
    assert view_sphere_coverage(np.zeros((0, 7)), eye).sum() == 0


def test_unreachable_closest_moves_to_the_closest_pose_and_counts_its_view(fake_classifier):
    # the full frame: in the tiny preset's hand view the closest pose is out of view here
    env = make(
        fake_classifier, "scene.mode=robot", "env.unreachable=closest", "scene.camera.view=full"
    )
    _, info0 = env.reset(seed=0)
    before = env.view_image
    _, r, _, _, info = env.step(np.array(UNREACHABLE))
    assert not info["reachable"] and not info["refused"]
    assert info["position_error_m"] > 0.05  # the miss is reported
    assert not np.array_equal(info["achieved_pose"], info0["achieved_pose"])  # the arm moved
    assert not np.array_equal(env.view_image, before)  # and the view is the one from there
    assert info["reward_terms"]["unreachable"] == 0.0 and r != env.cfg.env.unreachable_penalty
    assert env.look_ahead(np.array(UNREACHABLE)).reachable  # no step is refused
    env.close()


def test_fused_gain_rewards_add_up_to_what_the_episode_gained(fake_classifier):
    from nbv.classifier.metrics import confidence_difference

    env = make(
        fake_classifier,
        "scene.mode=objects",
        "env.reward=fused_gain",
        "env.observation=deployable",
        "env.out_of_view_penalty=0",
    )
    rng = np.random.default_rng(3)
    for episode in range(3):
        _, info = env.reset(seed=episode)
        start = confidence_difference(info["fused_probabilities"], info["true_class"])
        total, gains = 0.0, []
        for _ in range(env.cfg.env.steps_per_episode):
            _, r, _, _, info = env.step(rng.uniform(-1, 1, 7))
            total += r
            gains.append(r)
        end = confidence_difference(info["fused_probabilities"], info["true_class"])
        assert total == pytest.approx(env.cfg.env.reward_scale * (end - start), abs=1e-4)
        assert any(abs(g) > 1e-6 for g in gains)
    env.close()


def test_delta_actions_move_relative(fake_classifier):
    env = make(fake_classifier, "env.action_mode=delta", "scene.mode=objects")
    _, info0 = env.reset(seed=0)
    _, _, _, _, info1 = env.step(np.zeros(7))
    assert np.allclose(info0["achieved_pose"], info1["achieved_pose"], atol=1e-9)
    env.close()


def test_a_refused_pose_leaves_the_arm_and_the_view_unchanged(fake_classifier):
    from nbv.geometry import axis_angle_to_quat

    env = make(fake_classifier, "scene.mode=robot")
    _, info0 = env.reset(seed=0)
    before = env.view_image
    q = axis_angle_to_quat(np.array([0.0, 1.0, 0.0]), -np.pi / 2)  # approach axis back at the robot
    _, _, _, _, info = env.step(np.concatenate([[1.0, 1.0, 1.0], q]))
    assert not info["reachable"]
    assert np.array_equal(info["achieved_pose"], info0["achieved_pose"])
    assert np.array_equal(env.view_image, before)
    assert np.array_equal(info["probabilities"], info0["probabilities"])
    assert info["position_error_m"] > 0.05
    env.close()


def test_two_phase_step_matches_step(fake_classifier):
    a, b = make(fake_classifier), make(fake_classifier)
    oa, _ = a.reset(seed=3)
    image = b.begin_reset(seed=3)
    ob, _ = b.end_reset(fake_classifier.predict_proba(image[None])[0])
    assert np.array_equal(oa, ob)
    rng = np.random.default_rng(0)
    refused = 0
    for _ in range(12):
        action = rng.uniform(-1, 1, 7)
        ra = a.step(action)
        image = b.begin_step(action)
        refused += image is None
        rb = b.end_step(None if image is None else fake_classifier.predict_proba(image[None])[0])
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
        if ra[3]:
            a.reset()
            b.end_reset(fake_classifier.predict_proba(b.begin_reset()[None])[0])
    assert refused > 0  # random robot-mode actions: some poses are refused without a render
    a.close()
    b.close()


def test_two_phase_calls_out_of_order_fail_clearly(fake_classifier):
    env = make(fake_classifier)
    with pytest.raises(RuntimeError, match="reset"):
        env.begin_step(np.zeros(7))
    env.begin_reset(seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.begin_step(np.zeros(7))  # the reset is not finished
    with pytest.raises(ValueError, match="probabilities"):
        env.end_reset(None)
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="end_step"):
        env.end_step(None)
    env.begin_step(np.zeros(7))
    with pytest.raises(RuntimeError, match="end_step"):
        env.begin_step(np.zeros(7))
    env.close()


def test_deferred_classifier_refuses_a_plain_step():
    from nbv.env import DeferredClassifier

    env = NextBestViewEnv(load_config("tiny"), classifier=DeferredClassifier())
    with pytest.raises(RuntimeError, match="BatchedVecEnv"):
        env.reset(seed=0)
    image = env.begin_reset(seed=0)
    env.end_reset(np.full(env.n_classes, 1.0 / env.n_classes))
    assert image.shape == (48, 48, 3)
    with pytest.raises(RuntimeError, match="BatchedVecEnv"):
        env.step(np.zeros(7))
    env.close()


def test_end_step_checks_its_probabilities_against_begin_step(fake_classifier):
    env = make(fake_classifier)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    seen = set()
    for _ in range(30):
        image = env.begin_step(rng.uniform(-1, 1, 7))
        seen.add(image is None)
        wrong = np.full(env.n_classes, 1.0 / env.n_classes) if image is None else None
        with pytest.raises(ValueError, match="end_step"):
            env.end_step(wrong)
        right = None if image is None else fake_classifier.predict_proba(image[None])[0]
        if env.end_step(right)[3]:
            env.reset()
    assert seen == {True, False}
    env.close()


@pytest.mark.parametrize("mode", ["objects", "robot"])
def test_the_hand_view_follows_the_held_object(fake_classifier, mode):
    """In the hand view the env sees the window around the object's frame: in objects mode the
    object sits at the image centre whatever the pose, and "in view" means inside the window."""
    env = make(fake_classifier, f"scene.mode={mode}", "scene.camera.view=hand")
    try:
        _, info = env.reset(seed=3)
        assert info["in_view"]
        for a in np.random.default_rng(0).uniform(-1, 1, (4, 7)):
            *_, info = env.step(a)
            scene = env.scene
            assert info["in_view"] == scene.in_view()
            uv, _ = scene.camera.project(scene.object_pose[None, :3])
            np.testing.assert_allclose(uv[0], [24.0, 24.0], atol=1e-6)  # 48 px: the centre
            if mode == "objects" and info["in_view"]:
                ys, xs = np.nonzero((scene.render() < 250).any(axis=2))
                assert abs(xs.mean() - 24) < 8 and abs(ys.mean() - 24) < 8
    finally:
        env.close()


def test_an_episode_start_can_be_replayed(fake_classifier):
    """What a checkpointed agent resumes from: the state an episode's reset drew from."""
    env = make(fake_classifier, "scene.mode=robot", "env.object_order=random")
    try:
        env.reset(seed=5)
        obs, info = env.reset()
        start = env.episode_start()  # what this episode's reset drew from
        env.reset()
        env.replay_episode_start(start)
        again, info2 = env.reset()
        assert np.array_equal(obs, again) and info["true_class"] == info2["true_class"]
    finally:
        env.close()


def test_the_action_box_maps_actions_to_poses_and_back():
    from nbv.env.action_box import ActionBox

    box = ActionBox(np.array([0.4, 0.22, 0.5]), np.array([0.8, 0.32, 0.6]))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(50, 7))
    for a in actions:
        pose = box.to_pose(a)
        assert np.all(pose[:3] >= box.lo - 1e-12) and np.all(pose[:3] <= box.hi + 1e-12)
        assert np.isclose(np.linalg.norm(pose[3:]), 1.0)
        back = box.from_pose(pose)
        assert np.allclose(back[:3], a[:3], atol=1e-6)
        assert np.allclose(box.to_pose(back), pose, atol=1e-6)
    # the corners, and positions outside the box: clipped to +-1 as actions, +-2 as observations
    assert np.allclose(box.normalise(box.lo), -1.0) and np.allclose(box.normalise(box.hi), 1.0)
    far = box.hi + 10 * (box.hi - box.lo)
    assert np.allclose(box.from_pose(np.r_[far, 0, 0, 0, 1])[:3], 1.0)
    assert np.allclose(box.normalise(far), 2.0)
