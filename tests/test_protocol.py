"""The evaluation protocol (issue 28): baselines that check reachability with the arm's IK, a
new view that is a different view, a fixed tour chosen on validation, and starts that are
disjoint between training, validation and evaluation. Hand-made poses and views throughout."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import eval_summary, policy_headline
from nbv.classifier.metrics import confidence_difference, fuse_probabilities
from nbv.config import load_config
from nbv.env import NextBestViewEnv
from nbv.evaluate.rollout import rollout
from nbv.geometry import axis_angle_to_quat, quat_angle_deg
from nbv.policies import POLICIES
from nbv.policies.baselines import turned
from nbv.policies.tour import choose_tour


def _env(fake_classifier, *overrides: str) -> NextBestViewEnv:
    return NextBestViewEnv(load_config("tiny", list(overrides)), classifier=fake_classifier)


def _turn(pose: np.ndarray, degrees: float, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    return turned(pose, axis_angle_to_quat(np.asarray(axis), np.radians(degrees)))


def test_jitter_below_the_new_view_threshold_adds_nothing(fake_classifier):
    env = _env(
        fake_classifier,
        "scene.mode=objects",
        "env.reward=fused_gain",
        "env.observation=deployable",
        "env.fuse_probabilities=true",
        "env.new_view_min_rotation_deg=30",
        "env.new_view_min_position_m=0.1",
    )
    try:
        env.reset(seed=0)
        start = env.start_pose()
        _, info = env.reset(options={"object": 1, "pose": start})
        fused = info["fused_probabilities"].copy()
        for pose in (
            _turn(start, 3.0),  # a turn of 3 degrees
            _turn(start, 29.0, (1.0, 0.0, 0.0)),  # just below the threshold
            np.concatenate([start[:3] + [0.005, 0.0, 0.0], start[3:]]),  # a shift of 5 mm
        ):
            obs, reward, _, _, info = env.step(env.box.from_pose(pose))
            assert info["in_view"] and info["reachable"]
            assert not info["new_view"]
            # nothing fused, nothing paid: the probabilities of the view are its own
            np.testing.assert_array_equal(info["fused_probabilities"], fused)
            np.testing.assert_array_equal(obs[7:], fused.astype(np.float32))
            assert reward == 0.0 and info["reward_terms"]["fused_gain"] == 0.0
        # a turn of 60 degrees is a new view: fused in, and paid by what it adds
        before = confidence_difference(fused.astype(np.float64), 1)
        _, reward, _, _, info = env.step(env.box.from_pose(_turn(start, 60.0)))
        assert info["in_view"] and info["new_view"]
        expected = fuse_probabilities([fused, info["probabilities"]])
        np.testing.assert_allclose(info["fused_probabilities"], expected, atol=1e-6)
        gain = confidence_difference(expected, 1) - before
        assert reward == pytest.approx(10.0 * gain, abs=1e-5)
        # the same 60 degrees again, off by 3: the same view
        _, reward, _, _, info = env.step(env.box.from_pose(_turn(start, 63.0)))
        assert not info["new_view"] and reward == 0.0
    finally:
        env.close()


def test_the_earlier_new_view_rule_is_twice_the_ik_tolerances(fake_classifier):
    env = _env(
        fake_classifier,
        "scene.mode=objects",
        "env.new_view_min_rotation_deg=-1",
        "env.new_view_min_position_m=-1",
    )
    try:
        assert env.new_view_thresholds() == (1.0, 0.002)  # 2 x 0.5 deg, 2 x 1 mm
        env.reset(seed=0)
        start = env.start_pose()
        env.reset(options={"object": 0, "pose": start})
        _, _, _, _, info = env.step(env.box.from_pose(_turn(start, 3.0)))
        assert info["new_view"]  # 3 degrees was a new view before
    finally:
        env.close()
    for bad, match in (
        ("env.new_view_min_rotation_deg=-0.5", r"new_view_min_rotation_deg: invalid value -0.5"),
        ("env.new_view_min_position_m=0", r"new_view_min_position_m: invalid value 0"),
        ("env.new_view_min_rotation_deg=-1", r"must be given to both or neither"),
    ):
        with pytest.raises(Exception, match=match):
            load_config("tiny", [bad])


def test_check_reachable_is_the_steps_own_solve_without_a_render(fake_classifier):
    overrides = ("scene.mode=robot",)
    env, plain = _env(fake_classifier, *overrides), _env(fake_classifier, *overrides)
    try:
        rng = np.random.default_rng(4)
        for e in (env, plain):
            e.reset(seed=1)
        seen = {True: 0, False: 0}
        for _ in range(12):
            action = rng.uniform(-1, 1, 7).astype(np.float32)
            before = env.scene.state()
            renders = env._renders
            ok = env.check_reachable(action)
            seen[ok] += 1
            # the arm is back where it was, nothing rendered or classified
            np.testing.assert_array_equal(env.scene.state().joints, before.joints)
            assert env._renders == renders
            _, _, _, _, info = env.step(action)
            _, _, _, _, info_plain = plain.step(action)
            assert info["reachable"] == ok == info_plain["reachable"]
            # what the step executed is what a step without the check does, bit for bit
            np.testing.assert_array_equal(info["achieved_pose"], info_plain["achieved_pose"])
            np.testing.assert_array_equal(env.view_image, plain.view_image)
        assert seen[True] and seen[False]
        assert info["ik_checks"] == 12 and info_plain["ik_checks"] == 0
    finally:
        env.close()
        plain.close()


def test_a_step_after_a_check_solves_only_what_was_not_checked(fake_classifier, monkeypatch):
    env = _env(fake_classifier, "scene.mode=robot")
    try:
        env.reset(seed=1)
        solves = []
        move = env._move
        monkeypatch.setattr(env, "_move", lambda pose: solves.append(1) or move(pose))
        rng = np.random.default_rng(5)
        action = next(
            a
            for a in (rng.uniform(-1, 1, 7).astype(np.float32) for _ in range(50))
            if env.check_reachable(a)
        )
        n = len(solves)
        assert env.check_reachable(action) and len(solves) == n  # asked again: remembered
        env.step(action)
        assert len(solves) == n  # the checked solution is executed, not solved again
        other = rng.uniform(-1, 1, 7).astype(np.float32)
        env.check_reachable(action)
        env.step(other)  # another action than the one checked: solved
        assert len(solves) == n + 2
        # a check, then a look-ahead of the same action, then the step: the preview wins
        target = next(
            a
            for a in (rng.uniform(-1, 1, 7).astype(np.float32) for _ in range(50))
            if env.check_reachable(a)
        )
        seen = env.look_ahead(target)
        renders = env._renders
        _, _, _, _, info = env.step(target)
        assert env._renders == renders
        np.testing.assert_allclose(info["probabilities"], seen.probabilities, atol=1e-6)
    finally:
        env.close()
    # unreachable: closest moves every step (nothing is refused), but a check says what it says
    # with refuse: whether the arm reaches the pose itself, so the IK-checked baselines command
    # the same poses in both envs
    answers = {}
    for mode in ("refuse", "closest"):
        env = _env(fake_classifier, "scene.mode=robot", f"env.unreachable={mode}")
        try:
            env.reset(seed=1)
            rng = np.random.default_rng(6)
            actions = [rng.uniform(-1, 1, 7) for _ in range(8)]
            answers[mode] = [env.check_reachable(a) for a in actions]
            if mode == "closest":
                turned_down = actions[answers[mode].index(False)]
                assert not env.check_reachable(turned_down)  # asked again: remembered
                info = env.step(turned_down)[4]
                assert not info["reachable"] and not info["refused"]  # it moved, to the closest
        finally:
            env.close()
    assert answers["closest"] == answers["refuse"]
    assert True in answers["refuse"] and False in answers["refuse"]


def test_choose_tour_by_hand():
    """Two starts of classes 0 and 1, three turns. Turn 0 shows class 0 well and class 1 badly,
    turn 1 shows both fairly, turn 2 is never reachable (NaN)."""
    nan = np.full(2, np.nan)
    views = np.array(
        [
            [[0.5, 0.5], [0.9, 0.1], [0.6, 0.4], nan],  # start of class 0
            [[0.5, 0.5], [0.8, 0.2], [0.3, 0.7], nan],  # start of class 1
        ]
    )
    true = np.array([0, 1])
    ranking, levels = choose_tour(views, true, steps=3)
    # first action: turn 0 gives C_diff +0.8 and -0.6 (mean +0.1); turn 1 +0.2, +0.4 (+0.3);
    # turn 2 leaves the start's 0, 0 (0)
    assert ranking[0] == [1, 0, 2]
    assert levels[0] == pytest.approx(0.3)
    # second, after turn 1: turn 0 fuses to 0.931 of class 0 and 0.632 of class 0 (C_diff
    # +0.862, -0.263: mean 0.2995)
    f0 = fuse_probabilities([[0.6, 0.4], [0.9, 0.1]])
    f1 = fuse_probabilities([[0.3, 0.7], [0.8, 0.2]])
    expected = np.mean([confidence_difference(f0, 0), confidence_difference(f1, 1)])
    assert expected < 0.3  # worse than turn 2, which adds nothing: 0.3
    assert ranking[1] == [2, 0]
    assert levels[1] == pytest.approx(0.3)
    assert ranking[2] == [0] and levels[2] == pytest.approx(expected)


def test_choose_tour_passes_over_a_turn_too_close_to_a_chosen_one():
    """Turns 0 and 1 are 10 degrees apart: after turn 0, turn 1 would not be a new view at test,
    so it adds nothing, though fusing its (near-identical) view again would look good."""
    from nbv.policies.tour import too_close

    z = np.array([0.0, 0.0, 1.0])
    library = np.array([axis_angle_to_quat(z, np.radians(a)) for a in (90.0, 100.0, 200.0)])
    close = too_close(library, 15.0)
    assert close.tolist() == [[True, True, False], [True, True, False], [False, False, True]]
    views = np.array([[[0.5, 0.5], [0.8, 0.2], [0.8, 0.2], [0.6, 0.4]]])  # one start, class 0
    true = np.array([0])
    ranking, levels = choose_tour(views, true, steps=2)
    assert ranking[1][0] == 1  # without the rule: the copy of turn 0 again (0.94 fused)
    ranking, levels = choose_tour(views, true, steps=2, close=close)
    assert ranking[0][0] == 0 and ranking[1] == [2, 1]
    f = fuse_probabilities([[0.8, 0.2], [0.6, 0.4]])
    assert levels[1] == pytest.approx(confidence_difference(f, 0))


def test_fixed_tour_applies_its_turns_and_replaces_an_unreachable_one(fake_classifier):
    env = _env(fake_classifier, "scene.mode=objects", "env.steps_per_episode=3")
    try:
        env.reset(seed=0)
        start = env.start_pose()
        z = np.array([0.0, 0.0, 1.0])
        library = [axis_angle_to_quat(z, np.radians(a)) for a in (90.0, 180.0, 270.0)]
        tour = {"library": library, "ranking": [[2, 0, 1], [2, 1, 0], [0, 1, 2]]}
        policy = POLICIES["fixed_tour"](env, tour=tour, steps=3)
        starts = {"object": np.array([0]), "pose": start[None]}
        rows = rollout(policy, env, starts, 3, "fixed_tour")
        angles = [
            float(quat_angle_deg(start[3:], np.array([r[c] for c in ("qx", "qy", "qz", "qw")])))
            for r in rows[1:]
        ]
        # 270 first; then 270 is taken, so the next-ranked 180; then 90
        assert angles == pytest.approx([90.0, 180.0, 90.0], abs=0.01)
        # the first is 270 degrees about z: 90 the other way round; the third 90
        q1 = np.array([rows[1][c] for c in ("qx", "qy", "qz", "qw")])
        q3 = np.array([rows[3][c] for c in ("qx", "qy", "qz", "qw")])
        assert float(quat_angle_deg(q1, q3)) == pytest.approx(180.0, abs=0.01)
    finally:
        env.close()
    # robot mode: a turn the arm cannot reach is replaced by the next-ranked one it reaches
    env = _env(fake_classifier, "scene.mode=robot")
    try:
        env.reset(seed=2)
        start = env.achieved_pose
        rng = np.random.default_rng(0)
        turns = [axis_angle_to_quat(rng.normal(size=3), rng.uniform(0.5, 3.0)) for _ in range(40)]
        ok = []
        for q in turns:
            ok.append(env.check_reachable(env.box.from_pose(turned(start, q))))
        bad, good = ok.index(False), ok.index(True)
        tour = {"library": turns, "ranking": [[bad, good]]}
        policy = POLICIES["fixed_tour"](env, tour=tour, steps=1)
        policy.reset({"achieved_pose": start})
        action, _ = policy.predict(np.zeros(1))
        np.testing.assert_allclose(action, env.box.from_pose(turned(start, turns[good])))
        assert not policy.no_candidate
    finally:
        env.close()


def test_evaluation_starts_are_disjoint_from_validation_and_training_starts(tmp_path):
    from nbv.agent.validation import validation_starts
    from nbv.env.factory import make_env_fn
    from nbv.stages.evaluation import evaluation_starts_config

    cfg = load_config("tiny", ["scene.mode=robot"])
    n = 3
    val = validation_starts(cfg, n, tmp_path / "val.npz")
    test = validation_starts(evaluation_starts_config(cfg), n, tmp_path / "test.npz")

    class Uniform:
        def predict_proba(self, images):  # type: ignore[no-untyped-def]
            return np.full((len(images), n), 1.0 / n)

    env = make_env_fn(cfg, None, cfg.seed, classifier=Uniform, monitor=False)()
    train = []
    try:
        for _ in range(10):
            _, info = env.reset()
            train.append(info["achieved_pose"])
    finally:
        env.close()
    train = np.array(train)
    assert len(test["pose"]) == n * cfg.eval.episodes_per_object
    for other in (val["pose"], train):
        gaps = np.linalg.norm(test["pose"][:, None, :3] - other[None, :, :3], axis=-1)
        assert gaps.min() > 1e-3  # no evaluation start is a validation or training start
    # the evaluation's starts are another draw of the same kind of poses, not a second copy
    assert not np.allclose(val["pose"][:3], test["pose"][:3])


def _summary(
    by_k: dict[str, list[tuple[float, float, float]]], random: tuple[float, ...] = (0.55, 0.6, 0.6)
) -> object:
    def h(final: float, deployable: bool, curve: list[float]) -> dict:
        return policy_headline(
            deployable=deployable,
            accuracy_fused=final,
            accuracy_fused_vs_actions=curve,
            accuracy_fused_ci95=[final - 0.1, final + 0.1],
            new_views_per_episode=3.0,
            ik_checks_per_episode=4.0,
        )

    return eval_summary(
        agent="agent5-deployable",
        steps=3,
        policies={
            "agent": h(0.8, True, [0.5, 0.7, 0.75, 0.8]),
            "random": h(random[-1], True, [0.5, *random]),
            "fixed_tour": h(0.7, True, [0.5, 0.65, 0.7, 0.7]),
            "random_blind": h(0.4, True, [0.5, 0.4, 0.4, 0.4]),
            "greedy_fused": h(0.9, False, [0.5, 0.8, 0.9, 0.9]),  # uses the simulator
            "oracle": h(1.0, False, [0.5, 1.0, 1.0, 1.0]),
        },
        agent_minus_policy_fused_by_k={
            p: [{"difference": d, "ci95": [lo, hi]} for d, lo, hi in v] for p, v in by_k.items()
        },
    )


def test_the_headline_compares_the_agent_with_the_strongest_label_free_baseline():
    from nbv.evaluate.report import headline, strongest_baseline

    zero = (0.0, 0.0, 0.0)
    s = _summary({"fixed_tour": [zero, (0.05, 0.01, 0.09), (0.05, -0.02, 0.12), (0.1, 0.02, 0.2)]})
    # the highest fused accuracy after all actions among the deployable baselines: not the
    # greedy look-ahead or the oracle, which score higher with the simulator (and the label)
    assert strongest_baseline(s) == "fixed_tour"
    lines = headline([s])
    assert lines[0].startswith("## Headline: label-free agents against the strongest")
    assert lines[2] == (
        "agent5-deployable does not beat fixed_tour, the strongest label-free baseline, at every "
        "k: it beats it after k = 1, 3; shows no detected difference after k = 2 actions "
        "(paired 95 % intervals over the start poses)."
    )
    assert (
        "| robot | agent5-deployable | fixed_tour | 1 | 70.0 | 65.0 | **+5.0 [+1.0, +9.0]** |"
        in lines
    )
    assert (
        "| robot | agent5-deployable | fixed_tour | 2 | 75.0 | 70.0 | +5.0 [-2.0, +12.0] |" in lines
    )
    # every label-free policy after all actions, and the fused greedy marked as using the
    # simulator; the oracle is not among them
    assert any(line.startswith("| robot | greedy_fused (uses the simulator) |") for line in lines)
    assert not any(line.startswith("| robot | oracle") for line in lines)
    behind = _summary(
        {"fixed_tour": [zero, (-0.1, -0.2, -0.01), (-0.1, -0.2, -0.05), (0.0, -0.1, 0.1)]}
    )
    assert (
        "is behind it after k = 1, 2; shows no detected difference after k = 3"
        in headline([behind])[2]
    )
    ahead = _summary({"fixed_tour": [zero, *[(0.1, 0.05, 0.15)] * 3]})
    assert headline([ahead])[2] == (
        "agent5-deployable beats fixed_tour, the strongest label-free baseline, after k = 1, 2, "
        "3 actions."
    )
    # at a reduced preset, a run that does not show the agent ahead at every k points to the
    # standard preset in one sentence; one that does, or a standard run, does not
    pointer = "the standard preset (`nbv sweep --config standard`) is where"
    assert pointer in headline([behind], "quick")[4]
    assert not any(pointer in line for line in headline([ahead], "quick"))
    assert not any(pointer in line for line in headline([behind], "standard"))


def test_the_headline_names_the_strongest_baseline_after_each_k_when_it_is_another():
    from nbv.evaluate.report import headline

    zero = (0.0, 0.0, 0.0)
    tour = [zero, (0.05, 0.01, 0.09), (0.05, -0.02, 0.12), (0.1, 0.02, 0.2)]
    rand = [zero, (0.02, -0.03, 0.07), (0.15, 0.1, 0.2), (0.2, 0.1, 0.3)]
    # fixed_tour is the strongest after all actions (0.7 against 0.6), random after 1 (0.68)
    # (greedy_fused, ahead of both at every k, uses the simulator: never the one compared)
    by_k = {"fixed_tour": tour, "random": rand, "greedy_fused": rand}
    lines = headline([_summary(by_k, random=(0.68, 0.6, 0.6))])
    assert "agent5-deployable does not beat fixed_tour" in lines[2]
    strict = (
        "agent5-deployable minus the label-free baseline strongest after each k: random after 1 "
        "(+2.0 [-3.0, +7.0]), fixed_tour after 2 (+5.0 [-2.0, +12.0]), fixed_tour after 3 "
        "(**+10.0 [+2.0, +20.0]**)."
    )
    assert strict in lines
    assert lines[lines.index(strict) + 2].startswith("(The strongest after each k is picked")
    # the same baseline strongest at every k: no such line
    assert not any(
        "strongest after each k" in line for line in headline([_summary({"fixed_tour": tour})])
    )


def test_an_evaluation_of_the_blind_protocol_is_read_with_the_blind_names(tmp_path):
    """A summary written before issue 28 (no ``protocol``): its random and sweep commanded poses
    blind, so they are read as random_blind and sweep_blind (their folders keep the old names),
    and never called IK-checked or mixed with the checked ones over seeds."""
    import json

    from nbv.evaluate.report import headline, seed_table, strongest_baseline
    from nbv.results import EvalSummary
    from nbv.run import RunLayout

    run = tmp_path / "old"
    files = RunLayout(run).evaluation("a5")
    old = {"agent": 0.8, "random": 0.6, "sweep": 0.7}
    for policy, final in old.items():
        files.metrics(policy).parent.mkdir(parents=True)
        files.metrics(policy).write_text(
            json.dumps({"accuracy_vs_actions": {"fused": [0.5, final]}, "deployable": True})
        )
    # as written then: without the IK checks, the no-candidate share and the curve
    h = policy_headline(accuracy_most_confident=0.5, new_views_per_episode=2.0)
    files.summary.write_text(
        json.dumps(
            {
                "agent": "a5",
                "preset": "tiny",
                "mode": "robot",
                "classifier": "robot_pre",
                "observation": "deployable",
                "episodes_per_object": 1,
                "steps": 1,
                "greedy_candidates": 2,
                "policies": {
                    p: {**h, "accuracy_fused": v, "refused_actions": 0.5} for p, v in old.items()
                },
                "agent_minus_policy_fused": {
                    "random": {"difference": 0.2, "ci95": [0.1, 0.3]},
                    "sweep": {"difference": 0.1, "ci95": [-0.1, 0.3]},
                },
            }
        )
    )
    s = EvalSummary.load(files.summary)
    assert s.protocol == 1
    assert list(s.policies) == ["agent", "random_blind", "sweep_blind"]
    assert list(s.agent_minus_policy_fused) == ["random_blind", "sweep_blind"]
    assert strongest_baseline(s) == "sweep_blind"
    assert any("| robot | random_blind |" in line for line in headline([s]))
    lines = seed_table([run])
    assert "| a5 | sweep_blind | 1 | +10.0 |" in lines  # read from the folder eval/a5/sweep
    assert not any("| random |" in line or "| sweep |" in line for line in lines)


def test_tied_policies_stay_apart_in_the_accuracy_figure(tmp_path):
    from nbv.evaluate import plots

    names = ["agent", "start_only", "random", "sweep", "fixed_tour", "random_blind", "oracle"]
    looks = plots.policy_styles(names)
    # each policy its own colour, marker and line style, and its own sideways offset
    assert len({(v["color"], v["marker"], v["ls"]) for v in looks.values()}) == len(names)
    offsets = [v["offset"] for v in looks.values()]
    assert len(set(offsets)) == len(names) and max(map(abs, offsets)) <= 0.2
    assert looks["agent"]["lw"] > looks["random"]["lw"]
    tied = {"fused": [0.5, 0.5], "most_confident": [0.5, 0.5], "oracle_best": [0.5, 0.5]}
    path = tmp_path / "acc.png"
    plots.accuracy_vs_actions({p: tied for p in names}, path, "tied")
    assert path.stat().st_size > 1000


def test_a_video_frame_says_the_step_and_marks_a_refused_one(fake_classifier):
    from nbv.env.frame import REFUSED

    env = NextBestViewEnv(
        load_config("tiny", ["scene.mode=robot"]),
        classifier=fake_classifier,
        render_mode="rgb_array",
        render_size=200,
    )
    try:
        env.reset(seed=0)
        before = env.render()
        rng = np.random.default_rng(3)
        seen = {True: 0, False: 0}
        for _ in range(40):
            _, _, _, truncated, info = env.step(rng.uniform(-1, 1, 7))
            frame = env.render()
            assert frame.shape == (200, 200, 3)
            # the caption changes with the step: never the frame before, even when refused
            assert not np.array_equal(frame, before)
            border = frame[1, 100].tolist() == list(REFUSED)
            assert border == info["refused"]
            seen[info["refused"]] += 1
            before = frame
            if truncated:
                env.reset()
                before = env.render()
        assert seen[True] and seen[False]
    finally:
        env.close()
