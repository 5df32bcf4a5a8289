"""The policy registry: a new baseline is one class in one file, and nothing else is edited."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import tiny_copy
from nbv.errors import ConfigError


def test_a_new_baseline_is_one_class_and_is_checked_evaluated_and_reported(
    tiny_run: Path, tmp_path: Path
):
    from nbv.config import load_config
    from nbv.evaluate.report import write_report
    from nbv.policies import POLICIES, Baseline, Cost, Knowledge
    from nbv.results import EvalSummary
    from nbv.run import RunLayout
    from nbv.stages.evaluation import evaluate_agent

    with pytest.raises(ConfigError, match="eval.policies: invalid value 'toy_stay'"):
        load_config("tiny", ["eval.policies=[random, toy_stay]"])

    class ToyStay(Baseline):  # the one edit: a class
        name = "toy_stay"
        description = "toy: stays at the start pose"
        knows = Knowledge(False, False, False)
        cost = Cost(renders="1", ik_checks="0")

        def next_action(self) -> np.ndarray:
            return self.env.box.from_pose(self.start_pose)

    try:
        assert POLICIES["toy_stay"] is ToyStay
        run, cfg = tiny_copy(
            tiny_run,
            tmp_path / "run",
            ["eval.policies=[random, toy_stay]", "eval.episodes_per_object=1"],
        )
        summary = evaluate_agent(cfg, run, "agent1")
        assert list(summary.policies) == ["random", "toy_stay"]
        toy = summary.policies["toy_stay"]
        assert toy.description == ToyStay.description and toy.deployable
        assert toy.new_views_per_episode == 1.0  # it never leaves the start view
        assert summary.policies["random"].new_views_per_episode > 1.0
        files = RunLayout(run).evaluation("agent1")
        assert files.steps("toy_stay").exists() and files.metrics("toy_stay").exists()
        # the summary reads back typed, and the report shows the new row with its description
        assert EvalSummary.load(files.summary).policies["toy_stay"] == toy
        md, _ = write_report(run)
        assert "| toy_stay | toy: stays at the start pose | deployable |" in md.read_text()
    finally:
        POLICIES.pop("toy_stay", None)


def test_a_policy_needs_a_description_and_a_name_of_its_own():
    from nbv.policies import POLICIES, Baseline

    with pytest.raises(ValueError, match="has no description"):

        class NoWords(Baseline):
            name = "no_words"

    with pytest.raises(ValueError, match="registered twice"):

        class Random2(Baseline):
            name = "random"
            description = "another random"

    assert "no_words" not in POLICIES
    assert POLICIES["random"].__name__ == "RandomViews"


def test_what_each_built_in_policy_knows_comes_from_its_class():
    from nbv.policies import knowledge, policy

    assert knowledge("oracle") == policy("oracle").knows
    assert knowledge("oracle").label_in_choice and knowledge("greedy").simulator_look_ahead
    assert knowledge("agent", "paper").label_in_observation
    assert knowledge("agent", "deployable").deployable
    assert policy("greedy_fused").reference and not policy("greedy").reference
    with pytest.raises(KeyError, match="no policy 'bogus'"):
        policy("bogus")


def test_nbv_config_policies_lists_the_registry(capsys: pytest.CaptureFixture[str]):
    from nbv.cli import main
    from nbv.policies import policy_names

    assert main(["config", "policies"]) == 0
    out = capsys.readouterr().out
    rows = [line.split(" | ")[0].lstrip("| ") for line in out.splitlines()[2:]]
    assert tuple(rows) == policy_names()
    assert "| oracle | uses label_in_choice, simulator_look_ahead | 1 + K |" in out
