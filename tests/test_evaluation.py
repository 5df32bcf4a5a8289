"""Rollouts in robot mode with a stand-in classifier whose probabilities depend on the view, so
refusals occur and policies differ: look-ahead that leaves the simulator as it was and executes
what it scored, new views, work counters, what each policy knows."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import fake_evaluation, tiny_copy
from nbv.classifier.metrics import fuse_probabilities
from nbv.config import load_config
from nbv.env import NextBestViewEnv
from nbv.evaluate.metrics import evaluate_episodes, to_episodes
from nbv.evaluate.rollout import rollout
from nbv.policies import POLICIES, knowledge


@pytest.fixture
def robot_env(fake_classifier):
    env = NextBestViewEnv(
        load_config("tiny", ["scene.mode=robot", "env.steps_per_episode=4"]),
        classifier=fake_classifier,
    )
    yield env
    env.close()


def _starts(env: NextBestViewEnv, per_object: int = 2) -> dict[str, np.ndarray]:
    env.reset(seed=3)
    objects, poses = [], []
    for k in range(env.n_classes):
        env.scene.set_object(k)
        for _ in range(per_object):
            objects.append(k)
            poses.append(env.start_pose())
    return {"object": np.array(objects), "pose": np.array(poses)}


def _table(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def test_look_ahead_leaves_the_simulator_as_it_was(robot_env):
    env = robot_env
    env.reset(seed=0)
    before = (env.scene.state(), env.scene.render())
    rng = np.random.default_rng(1)
    seen = [env.look_ahead(rng.uniform(-1, 1, 7)) for _ in range(6)]
    assert any(s.reachable for s in seen) and any(not s.reachable for s in seen)
    after = (env.scene.state(), env.scene.render())
    np.testing.assert_array_equal(before[0].joints, after[0].joints)
    np.testing.assert_array_equal(before[0].object_pose, after[0].object_pose)
    np.testing.assert_array_equal(before[1], after[1])
    # a classifier that fails mid-look-ahead: the simulator is still put back
    good = env.classifier

    class Failing:
        def predict_proba(self, images):  # type: ignore[no-untyped-def]
            raise RuntimeError("classifier failed")

    reachable = next(
        a for a in (rng.uniform(-1, 1, 7) for _ in range(100)) if env.look_ahead(a).reachable
    )
    env.classifier = Failing()
    with pytest.raises(RuntimeError, match="classifier failed"):
        env.look_ahead(reachable)  # it moved the arm, then the forward failed
    env.classifier = good
    np.testing.assert_array_equal(before[0].joints, env.scene.state().joints)
    np.testing.assert_array_equal(before[1], env.scene.render())
    with pytest.raises(RuntimeError):
        env.begin_step(np.zeros(7))
        env.look_ahead(np.zeros(7))  # a step half done


def test_a_step_after_look_ahead_executes_the_scored_solution(robot_env, fake_classifier):
    env = robot_env
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    tried = 0
    while tried < 3:
        action = rng.uniform(-1, 1, 7).astype(np.float32)
        seen = env.look_ahead(action)
        if not seen.reachable:
            continue
        env.look_ahead(rng.uniform(-1, 1, 7))  # another candidate in between
        renders, calls = env._renders, env._calls
        _, _, _, _, info = env.step(action)
        tried += 1
        # executed, not redone: no new render, no new forward
        assert (info["renders"], info["classifier_calls"]) == (renders, calls)
        assert info["reachable"] and info["new_view"] == seen.in_view
        np.testing.assert_allclose(info["achieved_pose"], seen.achieved_pose, atol=1e-12)
        np.testing.assert_allclose(info["probabilities"], seen.probabilities, atol=1e-6)
        # and what the env shows is what the simulator now holds
        np.testing.assert_array_equal(env.view_image, env.scene.render())


@pytest.mark.parametrize("name", ["greedy", "greedy_fused", "oracle"])
def test_look_ahead_baselines_execute_what_they_scored(robot_env, name):
    env = robot_env
    policy = POLICIES[name](env, seed=0, candidates=4, steps=4)
    starts = _starts(env, 1)
    scored, fused_before = [], []
    predict = policy.predict

    def spy(obs, deterministic=True):
        fused_before.append(env.fused_probabilities)
        out = predict(obs, deterministic)
        scored.append(policy.scored)
        return out

    policy.predict = spy  # type: ignore[method-assign]
    previews = []
    look_ahead = env.look_ahead

    def count(action):  # type: ignore[no-untyped-def]
        seen = look_ahead(action)
        previews.append(seen.reachable)
        return seen

    env.look_ahead = count  # type: ignore[method-assign]
    rows = rollout(policy, env, starts, 4, name)
    executed = [r for r in rows if r["step"] > 0]
    assert len(executed) == len(scored) == 3 * 4
    assert len(previews) == 3 * 4 * 4
    checked = 0
    for i, (row, score) in enumerate(zip(executed, scored, strict=True)):
        reachable = previews[4 * i : 4 * i + 4]
        # a refused candidate is never commanded while one of the K was reachable; with all K
        # refused the arm stays (nothing refused, no new view) and the row says so
        assert row["reachable"]
        assert row["no_candidate"] == (not any(reachable))
        if score == -np.inf:  # no candidate brought a new view: a reachable one, unscored
            assert not row["new_view"]
            continue
        checked += 1
        probs = np.array([row[f"p{k}"] for k in range(env.n_classes)])
        if name == "greedy":
            value = row["max_prob"]
        elif name == "oracle":
            value = row["cdiff"]
        else:  # what the view adds to the fused belief: its max after fusing it in
            value = fuse_probabilities([fused_before[i], probs]).max()
        assert value == pytest.approx(score, abs=1e-6)
        assert row["reachable"] and row["in_view"] and row["new_view"]
        assert probs.max() == pytest.approx(row["max_prob"])
    assert checked >= 6
    # renders: the start view and every reachable candidate, each classified once; the
    # executed view is the candidate's (no new render, no new forward); a stay renders anew
    ep = to_episodes(_table(rows))
    stays = sum(r["no_candidate"] for r in executed)
    assert int(ep.renders.sum()) == 3 + sum(previews) + stays
    assert int(ep.classifier_calls.sum()) == 3 + sum(previews) + stays
    assert int(ep.ik_checks.sum()) == len(previews)


def test_refused_steps_are_no_new_views_and_policies_differ(robot_env):
    env = robot_env
    starts = _starts(env, 2)
    metrics = {}
    for name in ("start_only", "random", "sweep", "random_blind", "sweep_blind"):
        rows = rollout(POLICIES[name](env, seed=0, steps=4), env, starts, 4, name)
        ep = to_episodes(_table(rows))
        metrics[name] = evaluate_episodes(ep, env.n_classes)
        for prev, row in zip(rows, rows[1:], strict=False):
            if row["step"] == 0:
                assert row["new_view"] and row["renders"] == 1
                continue
            if not row["reachable"]:  # refused: the old view and its probabilities
                assert not row["new_view"]
                assert row["renders"] == prev["renders"]
                assert [row[f"p{k}"] for k in range(3)] == [prev[f"p{k}"] for k in range(3)]
            else:
                assert row["renders"] == prev["renders"] + 1
                if row["new_view"]:
                    assert row["in_view"]
            if name in ("random", "sweep"):  # each commanded pose was checked first
                assert row["ik_checks"] >= row["step"]
    assert metrics["start_only"]["refused_actions"] == 0.0
    # the start pose again and again: re-rendered, but the same view, fused once
    assert metrics["start_only"]["new_views_per_episode"] == 1.0
    assert metrics["start_only"]["renders_per_episode"] == 5.0
    # much of the box is out of reach: blind poses are often refused ...
    assert metrics["random_blind"]["refused_actions"] > 0.2
    assert metrics["random_blind"]["new_views_per_episode"] < 5.0
    # ... the IK-checked baselines command none of those, and pay in IK checks instead
    for name in ("random", "sweep"):
        assert metrics[name]["refused_actions"] == 0.0
        assert metrics[name]["ik_checks_per_episode"] >= 4.0
    assert metrics["random_blind"]["ik_checks_per_episode"] == 0.0
    # a blind draw is refused often, so the checked random needs more checks than actions
    assert metrics["random"]["ik_checks_per_episode"] > 4.0
    assert (
        metrics["random"]["new_views_per_episode"]
        > metrics["random_blind"]["new_views_per_episode"]
    )
    cdiffs = {n: m["cdiff"]["mean"]["best"] for n, m in metrics.items()}
    assert len(set(cdiffs.values())) == 5  # the policies see different views


@pytest.mark.parametrize("sampler", ["uniform", "paper"])
def test_random_baseline_draws_poses_with_the_scene_sampler(fake_classifier, sampler):
    from nbv.geometry import sample_poses

    cfg = load_config("tiny", ["scene.mode=objects", f"scene.rotation_sampler={sampler}"])
    env = NextBestViewEnv(cfg, classifier=fake_classifier)
    try:
        policy = POLICIES["random_blind"](env, seed=5)
        actions = np.array([policy.next_action() for _ in range(4000)])
        poses = np.array([env.action_to_pose(a.astype(np.float64)) for a in actions])
        assert np.all(poses[:, :3] >= env.scene.box_lo_m - 1e-6)
        assert np.all(poses[:, :3] <= env.scene.box_hi_m + 1e-6)
        # the largest |component| of a uniform rotation's quaternion averages 0.779; the paper
        # sampler's normalised U(-1, 1)^4 gives 0.726 (100k samples each; s.e. here 0.0016)
        top = np.abs(poses[:, 3:]).max(axis=1).mean()
        assert top == pytest.approx({"uniform": 0.779, "paper": 0.726}[sampler], abs=0.008)
        expected = sample_poses(
            np.random.default_rng(5), 1, env.scene.box_lo_m, env.scene.box_hi_m, sampler
        )[0]
        np.testing.assert_allclose(poses[0], expected, atol=1e-6)
    finally:
        env.close()


def test_what_each_policy_knows():
    assert knowledge("agent", "paper").label_in_observation
    assert not knowledge("agent", "paper").deployable
    assert not knowledge("agent", "paper_code").deployable
    assert knowledge("agent", "deployable").deployable
    assert knowledge("oracle").label_in_choice and knowledge("oracle").simulator_look_ahead
    assert knowledge("greedy").simulator_look_ahead and not knowledge("greedy").deployable
    assert all(knowledge(n).deployable for n in ("start_only", "random", "sweep"))


def test_seed_table_gives_each_seeds_paired_difference_and_a_t_interval(tmp_path):
    from scipy import stats

    from nbv.evaluate.report import seed_table

    agent = [0.5, 0.6, 0.7, 0.8]  # after k = 0..3 actions
    random_by_seed = ([0.5, 0.5, 0.5, 0.6], [0.5, 0.4, 0.6, 0.7], [0.5, 0.6, 0.5, 0.5])
    runs = []
    for seed, rand in enumerate(random_by_seed):
        runs.append(tmp_path / f"s{seed}")
        fake_evaluation(runs[-1], {"agent": agent, "random": rand})
    lines = seed_table(runs)
    at = next(i for i, line in enumerate(lines) if line.startswith("| agent | minus"))
    assert lines[at].endswith("| k = 1 | k = 2 | k = 3 |")  # steps = 3: SEED_KS up to it
    row = next(line for line in lines[at:] if line.startswith("| a5 | random |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "3"
    # k = 1: +10, +20, +0 points; mean +10, t-interval 10 -+ t(2) * 10 / sqrt(3)
    half = stats.t.ppf(0.975, 2) * 10 / np.sqrt(3)
    assert cells[3] == f"+10.0, +20.0, +0.0: +10.0 [{10 - half:+.1f}, {10 + half:+.1f}]"
    # k = 2: +20, +10, +20 points: the interval is above zero, so it is bold
    assert cells[4].startswith("+20.0, +10.0, +20.0: **+16.7 [")
    acc = next(line for line in lines if line.startswith("| a5 | agent |"))
    assert "| 3 | 60.0 [60.0, 60.0] |" in acc  # the same curve in every run: no spread
    # one run: each value, no interval
    one = seed_table(runs[:1])
    assert "| a5 | random | 1 | 50.0 | 50.0 | 60.0 |" in one
    assert "| a5 | random | 1 | +10.0 | +20.0 | +20.0 |" in one
    assert any("from one run (one seed: no interval over seeds)" in line for line in one)
    assert any("over 3 runs (seeds): mean [95 % t-interval" in line for line in lines)
    # no most-confident curves, refusals or new views in these metrics: no such tables
    assert not any("most confident" in line or "Refused" in line for line in lines)


def test_seed_table_gives_the_most_confident_view_and_the_refusals_over_the_seeds(tmp_path):
    from scipy import stats

    from nbv.evaluate.report import seed_table

    runs = []
    for seed, refused in enumerate((0.5, 0.6, 0.7)):
        runs.append(tmp_path / f"s{seed}")
        extra = {
            "agent": {
                "accuracy_vs_actions": {"fused": [0.5, 0.9], "most_confident": [0.5, 0.7]},
                "refused_actions": 0.0,
                "new_views_per_episode": 2.0,
            },
            "random": {"refused_actions": refused, "new_views_per_episode": 2.0 - refused},
        }
        fake_evaluation(runs[-1], {"agent": [0.5, 0.9], "random": [0.5, 0.6]}, extra)
    lines = seed_table(runs)
    at = next(i for i, line in enumerate(lines) if "most confident single view" in line)
    assert "| a5 | agent | 3 | 70.0 [70.0, 70.0] |" in lines[at:]
    table = lines[at : lines.index("", at + 2)]  # random's metrics have no such curve
    assert not any(line.startswith("| a5 | random |") for line in table)
    half = stats.t.ppf(0.975, 2) * 0.1 / np.sqrt(3)  # refused 0.5, 0.6, 0.7: sd 0.1
    assert (
        f"| a5 | random | 3 | 60.0 [{100 * (0.6 - half):.1f}, {100 * (0.6 + half):.1f}] | "
        f"1.4 [{1.4 - half:.1f}, {1.4 + half:.1f}] |"
    ) in lines
    assert "| a5 | agent | 3 | 0.0 [0.0, 0.0] | 2.0 [2.0, 2.0] |" in lines


def test_the_seed_table_names_the_strongest_label_free_baseline_over_the_runs(tmp_path):
    from nbv.evaluate.report import seed_table

    runs = []
    for seed, (tour, rand) in enumerate(((0.7, 0.6), (0.6, 0.65), (0.75, 0.6))):
        runs.append(tmp_path / f"s{seed}")
        curves = {"agent": 0.8, "fixed_tour": tour, "random": rand, "greedy": 0.95}
        fake_evaluation(
            runs[-1],
            {p: [0.5, final] for p, final in curves.items()},
            {p: {"deployable": p != "greedy"} for p in curves},
        )
    lines = seed_table(runs)
    # fixed_tour: mean 0.683 over the runs, random 0.617; greedy is higher but not label-free
    # first the verdict in one sentence: the interval over the seeds reaches below zero
    assert lines[0] == (
        "Over 3 seeds: a5 does not beat fixed_tour, the strongest label-free baseline, at every "
        "k: it shows no detected difference after k = 1 actions (95 % t-intervals over the "
        "seeds of the paired differences)."
    )
    # then after how many actions the agent reaches 95 %: never within this one action
    assert lines[2] == (
        "Over 3 seeds: a5 does not reach 95 % fused accuracy within 1 actions (the mean over "
        "the seeds; each seed after k = -, -, -; -: not within 1)."
    )
    assert lines[4].startswith("Each deployable agent minus its strongest label-free baseline")
    table = lines[: lines.index("", 6)]
    rows = [line for line in table if line.startswith("| a5 |")]
    # +10, +20, +5 points: mean +11.7, the t-interval over 3 runs reaches below zero
    assert rows == ["| a5 | fixed_tour | 3 | +10.0, +20.0, +5.0: +11.7 [-7.3, +30.6] |"]


def test_the_seed_table_says_after_how_many_actions_the_agent_reaches_95_percent(tmp_path):
    from nbv.evaluate.report import seed_table

    agent_curves = ([0.5, 0.9, 0.95, 1.0], [0.5, 0.96, 0.97, 1.0], [0.5, 0.8, 0.9, 0.94])
    runs = []
    for seed, agent in enumerate(agent_curves):
        runs.append(tmp_path / f"s{seed}")
        curves = {"agent": agent, "random": [0.5, 0.6, 0.7, 0.8]}
        fake_evaluation(runs[-1], curves, {p: {"deployable": True} for p in curves})
    lines = seed_table(runs)
    # the mean: 0.887, 0.94, 0.98 after 1, 2, 3; each seed first at 95 % after 2, 1 and never
    assert (
        "Over 3 seeds: a5 reaches 95 % fused accuracy after k = 3 actions (the mean over the "
        "seeds; each seed after k = 2, 1, -; -: not within 3)."
    ) in lines
    one = seed_table(runs[1:2])
    assert "In one run: a5 reaches 95 % fused accuracy after k = 1 actions." in one
    # a policy that is not label-free gets no such sentence
    fake_evaluation(tmp_path / "lab", {"agent": [0.5, 1.0]}, {"agent": {"deployable": False}})
    assert not any("95 % fused accuracy" in line for line in seed_table([tmp_path / "lab"]))


def test_the_seed_table_gives_the_agent_minus_the_strongest_baseline_at_each_k(tmp_path):
    from scipy import stats

    from nbv.evaluate.report import seed_table

    def runs_with(tours: tuple[list[float], ...], folder: str) -> list:
        runs = []
        for seed, (tour, rand) in enumerate(zip(tours, ([0.6, 0.85], [0.65, 0.9]), strict=True)):
            runs.append(tmp_path / folder / f"s{seed}")
            curves = {
                "agent": [0.5, 0.8, 0.9],
                "fixed_tour": [0.5, *tour],
                "random": [0.5, *rand],
                "greedy": [0.5, 0.95, 0.95],  # ahead at every k, but not label-free
            }
            fake_evaluation(runs[-1], curves, {p: {"deployable": p != "greedy"} for p in curves})
        return runs

    # fixed_tour is ahead after 1 action, random after the last (2)
    lines = seed_table(runs_with(([0.75, 0.8], [0.7, 0.8]), "tour_first"))
    at = next(i for i, line in enumerate(lines) if "strongest after each k" in line)
    assert lines[at + 2] == "| agent | runs | k = 1 | k = 2 |"
    half = stats.t.ppf(0.975, 1) * np.std([5.0, 10.0], ddof=1) / np.sqrt(2)
    tour = f"fixed_tour: +5.0, +10.0: +7.5 [{7.5 - half:+.1f}, {7.5 + half:+.1f}]"
    rand = f"random: +5.0, +0.0: +2.5 [{2.5 - half:+.1f}, {2.5 + half:+.1f}]"
    assert lines[at + 4] == f"| a5 | 2 | {tour} | {rand} |"
    # the one strongest baseline (after all actions) is random at every k
    assert "| a5 | random | 2 | +20.0, +15.0: " in "\n".join(lines)
    # random strongest after every k: the stricter table would repeat that one, so it is left out
    same = seed_table(runs_with(([0.55, 0.8], [0.5, 0.8]), "random_always"))
    assert "| a5 | random | 2 |" in "\n".join(same)
    assert not any("strongest after each k" in line for line in same)


def test_a_delta_mode_agent_is_evaluated_beside_the_baselines(tiny_run, tmp_path):
    """With env.action_mode=delta the baselines raised "baselines command absolute poses" in
    the middle of the evaluation; now they get an env of their own that reads poses, on the
    same start poses as the agent."""
    import csv

    from nbv.cli import main

    run, _ = tiny_copy(
        tiny_run,
        tmp_path / "delta",
        ["env.action_mode=delta", "eval.policies=[agent, random, sweep]"],
    )
    assert main(["agent", "train", "--agent", "agent4", "--run", str(run)]) == 0
    assert main(["evaluate", "--agent", "agent4", "--run", str(run)]) == 0
    starts = {}
    for policy in ("agent", "random", "sweep"):
        with (run / "eval" / "agent4" / policy / "steps.csv").open() as fh:
            starts[policy] = [
                (r["object"], r["x"], r["qw"]) for r in csv.DictReader(fh) if r["step"] == "0"
            ]
    assert starts["agent"] == starts["random"] == starts["sweep"]


def test_agents_of_a_mode_share_their_baselines_episodes(tiny_run, tmp_path, capsys):
    """The baselines of agent4's evaluation are agent4-deployable's too (the same scene, env
    and starts; only the observation differs): evaluated once, copied byte for byte. An agent
    of another scene mode (agent1, robot mode) evaluates its own."""
    from nbv.run import RunLayout
    from nbv.stages.evaluation import baselines_key, evaluate_agent, evaluation_config

    run, cfg = tiny_copy(
        tiny_run, tmp_path / "run", ["eval.policies=[random, sweep]", "eval.episodes_per_object=1"]
    )
    key = {
        a: baselines_key(evaluation_config(cfg, a)[1])
        for a in ("agent4", "agent4-deployable", "agent1")
    }
    assert key["agent4"] == key["agent4-deployable"] != key["agent1"]
    evaluate_agent(cfg, run, "agent4")
    capsys.readouterr()
    evaluate_agent(cfg, run, "agent4-deployable")
    assert (
        "[eval agent4-deployable/random] the same episodes as agent4's" in capsys.readouterr().out
    )
    layout = RunLayout(run)
    for policy in ("random", "sweep"):
        for f in ("steps", "metrics"):
            a = getattr(layout.evaluation("agent4"), f)(policy).read_bytes()
            assert a == getattr(layout.evaluation("agent4-deployable"), f)(policy).read_bytes()
    evaluate_agent(cfg, run, "agent1")
    assert "the same episodes" not in capsys.readouterr().out
