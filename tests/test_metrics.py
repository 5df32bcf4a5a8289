"""Evaluation metrics on small hand-made episodes, every expected value computed by hand.

Three episodes, 3 classes, 3 actions each (step 0 = the start view):

- A (object 0, episode 0): action 2 is refused (the arm stays: the view after it is the view
  after action 1, no new view);
- C (object 0, episode 1): four new views;
- B (object 1, episode 0): action 3 gives a view cut by the image border (classified, not new).
"""

from __future__ import annotations

import numpy as np
import pytest

from nbv.classifier.metrics import confidence_difference
from nbv.evaluate.metrics import (
    accuracy_vs_actions,
    best_step,
    bootstrap_ci,
    decide,
    evaluate_episodes,
    paired_difference,
    paper_table,
    to_episodes,
)

# (probabilities, reachable, in_view) per step
A = [
    ([0.5, 0.3, 0.2], True, True),
    ([0.3, 0.6, 0.1], True, True),
    ([0.3, 0.6, 0.1], False, True),  # refused: the old view again
    ([0.5, 0.3, 0.2], True, True),
]
C = [
    ([0.4, 0.3, 0.3], True, True),
    ([0.3, 0.45, 0.25], True, True),
    ([0.8, 0.1, 0.1], True, True),
    ([0.5, 0.4, 0.1], True, True),
]
B = [
    ([0.1, 0.6, 0.3], True, True),
    ([0.3, 0.4, 0.3], True, True),
    ([0.2, 0.5, 0.3], True, True),
    ([0.9, 0.05, 0.05], True, False),  # cut by the border: very confident, and wrong
]


def _rows(steps: list, obj: int, episode: int) -> list[dict]:
    rows, renders = [], 0
    for t, (p, reachable, in_view) in enumerate(steps):
        p = np.array(p)
        renders += int(reachable)  # a refused step renders nothing
        rows.append(
            {
                "policy": "test",
                "object": obj,
                "episode": episode,
                "step": t,
                "true_class": obj,
                "predicted_class": int(np.argmax(p)),
                "conf_true": float(p[obj]),
                "cdiff": float(confidence_difference(p, obj)),
                "max_prob": float(p.max()),
                "reachable": reachable,
                "in_view": in_view,
                "new_view": t == 0 or (reachable and in_view),
                "renders": renders,
                "classifier_calls": renders,
                **{f"p{k}": float(v) for k, v in enumerate(p)},
            }
        )
    return rows


@pytest.fixture
def episodes():
    rows = _rows(A, 0, 0) + _rows(C, 0, 1) + _rows(B, 1, 0)
    rng = np.random.default_rng(0)
    rows = [rows[i] for i in rng.permutation(len(rows))]  # the order of rows must not matter
    table = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    return to_episodes(table)


def test_grouping_and_new_views(episodes):
    assert episodes.object.tolist() == [0, 0, 1]  # A, C, B
    assert episodes.new_view.tolist() == [
        [True, True, False, True],
        [True, True, True, True],
        [True, True, True, False],
    ]
    assert episodes.renders.tolist() == [3, 4, 4]


def test_best_pose_is_chosen_among_the_actions_not_the_start(episodes):
    # C_diff: A .2 -.3 -.3 .2 -> action 3 (the start's .2 does not count); C .1 -.15 .7 .1 -> 2;
    # B .3 .1 .2 -.85 -> 2
    assert best_step(episodes).tolist() == [3, 2, 2]
    assert best_step(episodes, 1).tolist() == [1, 1, 1]
    with pytest.raises(ValueError):
        best_step(episodes, 0)


def test_paper_table_by_hand(episodes):
    cd = paper_table(episodes, "cdiff")
    # object 0 = mean of A and C; object 1 = B; then the mean over the two objects
    assert cd["per_object"][0]["steps_to_best"] == pytest.approx(2.5)  # (3 + 2) / 2
    assert cd["per_object"][1]["best_change"] == pytest.approx(-0.1)  # .2 - .3: can be < 0
    expected = {
        "start": (0.15 + 0.3) / 2,
        "first": ((-0.3 - 0.15) / 2 + 0.1) / 2,
        "first_change": ((-0.5 - 0.25) / 2 - 0.2) / 2,
        "best": ((0.2 + 0.7) / 2 + 0.2) / 2,
        "best_change": ((0.0 + 0.6) / 2 - 0.1) / 2,
        "steps_to_best": (2.5 + 2.0) / 2,  # per-object means first: not (3 + 2 + 2) / 3
    }
    assert cd["mean"] == pytest.approx(expected)
    ct = paper_table(episodes, "conf_true")  # the best pose is still chosen by C_diff
    assert ct["mean"] == pytest.approx(
        {
            "start": ((0.5 + 0.4) / 2 + 0.6) / 2,
            "first": ((0.3 + 0.3) / 2 + 0.4) / 2,
            "first_change": ((-0.2 - 0.1) / 2 - 0.2) / 2,
            "best": ((0.5 + 0.8) / 2 + 0.5) / 2,
            "best_change": ((0.0 + 0.4) / 2 - 0.1) / 2,
            "steps_to_best": 2.25,
        }
    )


def test_fused_counts_each_new_view_once(episodes):
    # after 3 actions, A fuses its views 0, 1, 3: class 0 .5*.3*.5 = .075 > class 1 .3*.6*.3 =
    # .054 (right); fusing the refused repeat of view 1 again would give class 1 (.0324 > .0225)
    assert decide(episodes, 3, "fused").tolist() == [0, 0, 1]
    # after 1 action: A .15 < .18 and C .12 < .135 -> class 1 (wrong); B right
    assert decide(episodes, 1, "fused").tolist() == [1, 1, 1]
    curves = accuracy_vs_actions(episodes)
    assert curves["fused"] == pytest.approx([1.0, 1 / 3, 2 / 3, 1.0])


def test_most_confident_ignores_views_that_are_not_new(episodes):
    # B's cut-off view (max .9, class 0) is not a new view: its start view (.6, class 1) wins
    assert decide(episodes, 3, "most_confident").tolist() == [1, 0, 1]
    # after 1 action: A .6 > .5 and C .45 > .4 pick their wrong action-1 views; B keeps .6
    assert accuracy_vs_actions(episodes)["most_confident"] == pytest.approx(
        [1.0, 1 / 3, 2 / 3, 2 / 3]
    )


def test_oracle_best_after_k_actions(episodes):
    assert decide(episodes, 0, "oracle_best").tolist() == [0, 0, 1]  # the start view
    assert decide(episodes, 1, "oracle_best").tolist() == [1, 1, 1]  # action 1 only
    assert accuracy_vs_actions(episodes)["oracle_best"] == pytest.approx([1.0, 1 / 3, 2 / 3, 1.0])
    with pytest.raises(ValueError):
        decide(episodes, 1, "bogus")


def test_evaluate_episodes_counts_views_refusals_and_work(episodes):
    m = evaluate_episodes(episodes, 3)
    assert m["new_views_per_episode"] == pytest.approx(10 / 3)
    assert m["refused_actions"] == pytest.approx(1 / 9)
    assert m["out_of_view_actions"] == pytest.approx(1 / 9)
    assert m["renders_per_episode"] == pytest.approx(11 / 3)
    assert m["classifier_calls_per_episode"] == pytest.approx(11 / 3)
    assert m["accuracy_start_view"] == 1.0
    assert m["accuracy_best_pose_oracle"] == 1.0
    assert np.array(m["confusion_best_pose_oracle"]).tolist() == [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0],
    ]


def test_early_terminated_episode_is_padded_without_new_views():
    rows = _rows(C, 0, 0)[:2]  # ended after action 1
    rows += _rows(B, 1, 0)
    ep = to_episodes({k: np.array([r[k] for r in rows]) for k in rows[0]})
    assert ep.new_view[0].tolist() == [True, True, False, False]
    assert ep.reachable[0].tolist() == [True, True, True, True]
    assert ep.present[0].tolist() == [True, True, False, False]
    assert ep.cdiff[0].tolist() == pytest.approx([0.1, -0.15, -0.15, -0.15])
    # the rates are over the actions taken: C 1 action, B 3 (one of them cut off)
    m = evaluate_episodes(ep, 3)
    assert m["out_of_view_actions"] == pytest.approx(1 / 4)
    assert m["refused_actions"] == 0.0


def test_bootstrap_interval_by_hand():
    assert bootstrap_ci(np.ones(7)) == (1.0, 1.0)
    assert all(np.isnan(bootstrap_ci(np.array([]))))
    # four episodes, two right: the resampled mean is Binomial(4, 1/2) / 4, whose CDF is
    # 1/16, 5/16, 11/16, 15/16, 1 at 0, .25, .5, .75, 1: its 25 % and 75 % quantiles are .25, .75
    lo, hi = bootstrap_ci(np.array([0, 0, 1, 1]), resamples=20000, level=0.5)
    assert (lo, hi) == (0.25, 0.75)
    assert bootstrap_ci(np.array([0, 1, 1]), seed=3) == bootstrap_ci(np.array([0, 1, 1]), seed=3)
    assert bootstrap_ci(np.array([0.5])) == (0.5, 0.5)  # one episode: no spread


def test_bootstrap_interval_is_the_one_of_the_stored_runs():
    """scipy.stats.bootstrap replaced a hand-written percentile bootstrap (resample indices
    drawn with rng.integers from the seed, quantiles of the means): the intervals of the runs
    made before agree to rounding, so stored and new numbers mean the same."""
    rng = np.random.default_rng(5)
    for i in range(40):
        n = int(rng.integers(2, 300))
        x = rng.choice([-1.0, 0.0, 1.0], n) if i % 2 else (rng.random(n) < 0.6).astype(float)
        idx = np.random.default_rng(0).integers(0, n, (2000, n))
        means = x[idx].mean(axis=1)
        before = (np.quantile(means, 0.025), np.quantile(means, 0.975))
        assert bootstrap_ci(x) == pytest.approx(before, abs=1e-12)


def test_paired_difference_by_hand():
    a = np.array([1, 1, 0, 1])
    b = np.array([1, 0, 0, 1])
    d = paired_difference(a, b, resamples=20000)
    # differences 0, 1, 0, 0: the mean is 1/4; resampled, the count of 1s is Binomial(4, 1/4),
    # P(0) = 81/256 = .32 > .025, so the interval starts at 0; P(<= 2) = .95, P(<= 3) = .996
    assert d["difference"] == 0.25
    assert d["ci95"] == [0.0, 0.75]
    same = paired_difference(a, a)
    assert same == {"difference": 0.0, "ci95": [0.0, 0.0]}
    with pytest.raises(ValueError):
        paired_difference(a, b[:3])
