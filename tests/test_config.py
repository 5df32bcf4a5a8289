"""Configuration: presets load, overrides apply, bad keys and values fail with one clear line."""

from __future__ import annotations

from pathlib import Path

import pytest

from nbv.config import ExperimentConfig, load_config, preset_names, to_dict
from nbv.errors import ConfigError
from nbv.run import open_run, overlay


def test_every_preset_loads():
    names = preset_names()
    for required in (
        "tiny",
        "quick",
        "paper",
        "agent1",
        "agent2",
        "agent3",
        "agent4",
        "agent5",
        "paper_camera",
        "standard",
    ):
        assert required in names
    for name in names:
        assert isinstance(load_config(name), ExperimentConfig)


def test_paper_defaults_are_the_published_settings():
    cfg = load_config("paper")
    assert cfg.scene.camera.eye_m == (0.0, 0.27, 0.55)
    assert cfg.scene.camera.fov_deg == pytest.approx(54.43)
    assert cfg.scene.camera.size_px == 224
    assert cfg.dataset.poses == 2000
    assert (cfg.classifier.lr, cfg.classifier.weight_decay, cfg.classifier.batch_size) == (
        1e-3,
        1e-4,
        32,
    )
    assert cfg.classifier.hflip is False
    a = cfg.agent
    assert (a.batch_size, a.tau, a.lr, a.buffer_size, a.gamma, a.net_arch) == (
        256,
        0.005,
        3e-4,
        1_000_000,
        0.99,
        (64, 64),
    )
    assert load_config("paper_camera").scene.camera.eye_m == (0.003, 0.23, 0.53)


def test_agent_presets_match_the_paper_table():
    table = {
        "agent1": ("objects", "robot", 100, ""),
        "agent2": ("robot_pre", "robot", 100, ""),
        "agent3": ("objects", "objects", 100, ""),
        "agent4": ("objects", "objects", 10, ""),
        "agent5": ("robot_pre", "robot", 10, "agent4"),
    }
    base = load_config("quick")
    for name, (clf, mode, steps, init) in table.items():
        cfg = overlay(base, name)
        assert (
            cfg.env.classifier,
            cfg.scene.mode,
            cfg.env.steps_per_episode,
            cfg.agent.init_from,
        ) == (clf, mode, steps, init)
        assert cfg.dataset == base.dataset  # the overlay changes only what the paper's table names


def test_overrides_are_typed():
    cfg = load_config(
        "tiny", ["scene.camera.size_px=48", "agent.net_arch=[32, 32]", "env.observation=deployable"]
    )
    assert cfg.scene.camera.size_px == 48
    assert cfg.agent.net_arch == (32, 32)
    assert cfg.env.observation == "deployable"
    assert (
        load_config("tiny", ["scene.arm.position_tolerance_m=1e-3"]).scene.arm.position_tolerance_m
        == 0.001
    )


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("scene.camra.size_px=3", "unknown key 'scene.camra'"),
        ("scene.camera.size_px=abc", "scene.camera.size_px: invalid value 'abc'"),
        (
            "scene.camera.size_px=2",
            "scene.camera.size_px: invalid value 2 (allowed: a finite number in [8",
        ),
        ("scene.mode=arm", "scene.mode: invalid value 'arm' (allowed: robot | objects)"),
        ("classifier.hflip=3", "classifier.hflip: invalid value 3 (allowed: bool)"),
        ("dataset.split=[0.5, 0.5, 0.5]", "dataset.split"),
        ("scene.camera.eye_m=[1, 2]", "scene.camera.eye_m: invalid value [1, 2]"),
        ("agent.ent_coef=lots", "agent.ent_coef: invalid value 'lots'"),
        ("nokey", "expected key.path=value"),
        # values that used to pass validation and fail later with a traceback (or hang)
        ("agent.target_entropy=auto_1", "agent.target_entropy: invalid value 'auto_1'"),
        ("agent.ent_coef=auto_x", "agent.ent_coef: invalid value 'auto_x'"),
        ("agent.ent_coef=nan", "agent.ent_coef: invalid value 'nan'"),
        ("agent.ent_coef=-0.1", "agent.ent_coef: invalid value '-0.1' (allowed: auto"),
        ("env.reward_scale=.inf", "env.reward_scale: invalid value inf (allowed: a finite"),
        ("agent.buffer_size=1000000000000", "agent.buffer_size: invalid value 1000000000000"),
        ("dataset.poses=1000000000000", "dataset.poses: invalid value 1000000000000"),
        ("dataset.split=[0.5, 0.5, 0]", "dataset.split: invalid value [0.5, 0.5, 0"),
        ("dataset.split=[0.98, 0.01, 0.01]", "dataset.split"),  # 1 % of 40 poses: no image
        ("reproduce.agents=[agent9]", "reproduce.agents: invalid value 'agent9'"),
        ("reproduce.agents=[agent4-bogus]", "reproduce.agents: invalid value 'agent4-bogus'"),
        (
            "reproduce.agents=[agent5-deployable, agent4-deployable]",
            "'agent5-deployable' starts from 'agent4-deployable', which must come before it",
        ),
        ("eval.policies=[agent, bogus]", "eval.policies: invalid value 'bogus'"),
    ],
)
def test_bad_values_name_key_value_and_allowed(override, needle):
    with pytest.raises(ConfigError) as err:
        load_config("tiny", [override])
    msg = str(err.value)
    assert needle in msg
    assert "\n" not in msg


def test_keeping_the_entropy_coefficient_needs_a_learnt_one():
    with pytest.raises(
        ConfigError, match="agent.init_ent_coef: invalid value 'keep' with agent.ent_coef=0.1"
    ):
        load_config("tiny", ["agent.init_ent_coef=keep", "agent.ent_coef=0.1"])
    assert load_config("tiny", ["agent.init_ent_coef=keep"]).agent.init_ent_coef == "keep"


def test_unknown_preset_lists_presets():
    with pytest.raises(ConfigError, match="presets: .*quick"):
        load_config("quik")


def test_yaml_file_with_extends(tmp_path: Path):
    f = tmp_path / "mine.yaml"
    f.write_text("extends: tiny\nscene:\n  camera:\n    size_px: 40\n")
    cfg = load_config(str(f))
    assert cfg.scene.camera.size_px == 40
    assert cfg.scene.objects.count == 3  # from tiny
    (tmp_path / "bad.yaml").write_text("scene: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(str(tmp_path / "bad.yaml"))


def test_a_key_given_twice_is_refused_not_the_last_one_kept(tmp_path: Path):
    """PyYAML keeps the last of two equal keys silently; an edited config (a key added where it
    already was) must not run with a value other than the one its author read."""
    f = tmp_path / "twice.yaml"
    f.write_text("extends: tiny\nclassifier:\n  finetune_lr: 0.0001\n  finetune_lr: 0.0\n")
    with pytest.raises(ConfigError, match="key 'finetune_lr' is given twice"):
        load_config(str(f))
    run, _ = open_run(tmp_path / "r", "tiny")  # the same in a run folder's stored config
    text = (run / "config.yaml").read_text()
    assert "\n  epochs: " in text
    (run / "config.yaml").write_text(text.replace("\n  epochs: ", "\n  epochs: 3\n  epochs: ", 1))
    with pytest.raises(ConfigError, match="key 'epochs' is given twice"):
        open_run(run)
    with pytest.raises(ConfigError, match="given twice"):  # and in a --set value
        load_config("tiny", ["scene.camera={size_px: 40, size_px: 48}"])
    f.write_text("? [a, b]\n: 1\n")  # an unhashable key is still a YAML error, not a crash
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(str(f))
    f.write_text("extends: tiny\nclassifier:\n  finetune_lr: 0.0001\n")
    assert load_config(str(f)).classifier.finetune_lr == 0.0001


def test_run_folder_keeps_its_config(tmp_path: Path):
    run, cfg = open_run(tmp_path / "r", "tiny", ["seed=3"])
    assert (run / "config.yaml").exists()
    run2, cfg2 = open_run(tmp_path / "r")
    assert cfg2 == cfg
    open_run(tmp_path / "r", None, ["seed=3"])  # the same value is fine
    # nothing made with it yet: a corrected --set replaces the stored config
    assert open_run(tmp_path / "r", None, ["seed=5"])[1].seed == 5
    (run / "timings.json").write_text("{}")  # now something was made with seed 5
    with pytest.raises(ConfigError, match="seed: run has 5, given 4"):
        open_run(tmp_path / "r", None, ["seed=4"])


def test_a_damaged_stored_config_is_one_line_not_the_paper_defaults(tmp_path: Path):
    run, _ = open_run(tmp_path / "r", "tiny")
    text = (run / "config.yaml").read_text()
    cut = text[: text.index("\nagent:") + 1]  # cut at a line break: agent, eval, reproduce lost
    (run / "config.yaml").write_text(cut)
    with pytest.raises(ConfigError, match=r"damaged or incomplete \(no 'agent'"):
        open_run(run)
    (run / "config.yaml").write_text("")  # emptied: named so, not "no 'config'"
    with pytest.raises(ConfigError, match=r"config.yaml: damaged \(empty\); restore it") as err:
        open_run(run)
    assert "'config'" not in str(err.value)
    (run / "config.yaml").write_bytes(bytes(range(256)) * 4)  # random bytes: with the advice
    with pytest.raises(ConfigError, match=r"damaged, not text; restore it \(`nbv config show"):
        open_run(run)
    (run / "config.yaml").write_text("seed: [1\n")
    with pytest.raises(ConfigError, match=r"damaged, not valid YAML \(line 2, column 1: ") as err:
        open_run(run)
    assert "\n" not in str(err.value)
    # the advice, followed: `nbv config show` writes the stored config again
    import contextlib
    import io

    from nbv.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["config", "show", "--config", "tiny"]) == 0
    (run / "config.yaml").write_text(out.getvalue())
    assert open_run(run)[1] == load_config("tiny")


def test_a_malformed_yaml_file_is_one_line(tmp_path: Path):
    f = tmp_path / "bad.yaml"
    f.write_text("extends: tiny\nclassifier:\n  epochs: [3\n  width: 0.5\n")
    with pytest.raises(ConfigError) as err:
        load_config(str(f))
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"config file {str(f)!r}: not valid YAML")
    assert "line 4, column 8: expected ',' or ']'" in message


def test_long_stream_names_that_share_16_bytes_are_two_streams():
    from nbv.seeding import make_rng

    a = make_rng(0, "validation_starts_robot").integers(2**62)
    b = make_rng(0, "validation_starts_objects").integers(2**62)
    assert a != b
    # a name of up to 16 bytes keeps its stream: the validation starts of every run folder made
    # before are drawn again the same (the first number of seed 0's stream, as it always was)
    assert make_rng(0, "validation").integers(2**31) == 820537845
    # the names in use are distinct streams (a short name's word depends on its first 8 bytes)
    from nbv.seeding import _word

    names = ("validation", "fixed_tour", "split", "poses")
    assert len({_word(n) for n in names}) == len(names)


def test_an_agent_name_with_another_suffix_names_the_agent(tmp_path: Path):
    from nbv.stages.agents import agent_config

    cfg = load_config("tiny")
    with pytest.raises(ConfigError, match=r"--agent: invalid value 'agent4-\.\./\.\./x'"):
        agent_config(cfg, "agent4-../../x")
    assert agent_config(cfg, "agent4-deployable")[0] == "agent4-deployable"


def test_a_config_stored_before_a_key_was_added_is_complete(tmp_path: Path):
    """Run folders made before keys were added (config.ADDED_KEYS) still open, with the
    values that give the earlier behaviour; any other lost key is still refused."""
    import yaml

    from nbv.config import (
        ADDED_KEYS,
        ExperimentConfig,
        selection_metric,
        to_dict,
        with_overrides,
    )

    run, cfg = open_run(tmp_path / "r", "tiny", ["env.reward=fused_gain"])
    assert selection_metric(cfg) == "fused_cdiff"  # a new run: picked by what it is paid for
    data = yaml.safe_load((run / "config.yaml").read_text())
    defaults = to_dict(ExperimentConfig())
    for key in ADDED_KEYS:
        if key == "env.reward":  # kept: a fused_gain run of a version before agent.select_by
            continue
        section, *rest = key.split(".")
        node, default = data[section], defaults[section]
        for part in rest[:-1]:
            node, default = node[part], default[part]
        # a folder made before the key had its default (the tiny preset sets the hand view)
        if ADDED_KEYS[key] is None and node[rest[-1]] != default[rest[-1]]:
            continue
        del node[rest[-1]]
    (run / "config.yaml").write_text(yaml.safe_dump(data))
    # the defaults, but agent.select_by: before it, agents were picked by the per-view C_diff;
    # and a new view was any pose twice the IK tolerances from every fused view's
    # agent.init_ent_coef: SB3's agents started the coefficient again, SBX's kept it
    before = [
        f"{k}={v(data) if callable(v) else v}" for k, v in ADDED_KEYS.items() if v is not None
    ]
    assert before == [
        "agent.init_ent_coef=reset",
        "agent.select_by=cdiff",
        "env.new_view_min_rotation_deg=-1.0",
        "env.new_view_min_position_m=-1.0",
    ]
    reopened = open_run(run)[1]
    assert reopened == with_overrides(cfg, *before) and selection_metric(reopened) == "cdiff"
    sbx, _ = open_run(tmp_path / "sbx", "tiny", ["agent.backend=sbx"])
    stored = yaml.safe_load((sbx / "config.yaml").read_text())
    del stored["agent"]["init_ent_coef"]
    (sbx / "config.yaml").write_text(yaml.safe_dump(stored))
    assert open_run(sbx)[1].agent.init_ent_coef == "keep"
    del data["env"]["observation"]
    (run / "config.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"no 'env.observation'"):
        open_run(run)
    assert {k.split(".")[0] for k in ADDED_KEYS} <= set(to_dict(cfg))


def test_a_run_folder_of_an_older_version_still_opens(tmp_path: Path):
    """A config.yaml written by nbv at an older commit (tests/data) opens with today's code: a
    key added since without an entry in config.ADDED_KEYS would make it "damaged" (it did:
    classifier.finetune_lr); every value it stored is kept."""
    import shutil

    import yaml

    from nbv.config import to_dict

    stored = Path(__file__).parent / "data" / "run_config_tiny_10c9c1c.yaml"
    run = tmp_path / "old"
    run.mkdir()
    shutil.copy(stored, run / "config.yaml")
    cfg = open_run(run)[1]

    def kept(old: dict, new: dict, prefix: str = "") -> None:
        for key, value in old.items():
            assert key in new, f"{prefix}{key}"
            if isinstance(value, dict):
                kept(value, new[key], f"{prefix}{key}.")
            else:
                assert new[key] == value, f"{prefix}{key}: {new[key]!r} != {value!r}"

    kept(yaml.safe_load(stored.read_text()), to_dict(cfg))


def test_an_empty_yaml_file_is_refused(tmp_path: Path):
    (tmp_path / "empty.yaml").write_text("")
    with pytest.raises(ConfigError, match="is empty"):
        load_config(str(tmp_path / "empty.yaml"))


def test_a_folder_of_another_tool_is_not_taken_over(tmp_path: Path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "report.md").write_text("someone else's")
    with pytest.raises(ConfigError, match="not empty and is not an nbv run"):
        open_run(other, "tiny")
    assert (other / "report.md").read_text() == "someone else's"
    assert not (other / "config.yaml").exists()


def test_eval_policies_default_is_the_registry():
    from nbv.config import EvalConfig
    from nbv.policies import POLICIES, policy_names

    assert EvalConfig().policies == policy_names() == tuple(POLICIES)
    assert policy_names()[0] == "agent"  # the order the report shows them in


def test_round_trip_through_yaml():
    import yaml

    from nbv.config import from_dict

    cfg = load_config("quick")
    assert from_dict(ExperimentConfig, yaml.safe_load(yaml.safe_dump(to_dict(cfg)))) == cfg


def test_deployable_agent_variants():
    from nbv.stages.agents import agent_config

    base = load_config("quick")
    name, cfg = agent_config(base, "agent5", "deployable")
    assert name == "agent5-deployable"
    assert cfg.env.observation == "deployable"
    assert cfg.agent.init_from == "agent4-deployable"  # same observation size as its start
    assert agent_config(base, "agent5-deployable")[1] == cfg
    name, cfg = agent_config(base, "agent4")
    assert (name, cfg.env.observation, cfg.agent.init_from) == ("agent4", "paper", "")
    with pytest.raises(ConfigError, match="--agent"):
        agent_config(base, "agent7")


def test_finetune_steps_are_the_budget_of_an_agent_that_starts_from_another():
    from nbv.stages.agents import agent_config

    base = load_config("quick", ["agent.total_steps=300", "agent.finetune_steps=700"])
    for agent in ("agent5", "agent5-deployable"):
        assert agent_config(base, agent)[1].agent.total_steps == 700
    for agent in ("agent4", "agent4-deployable", "agent1"):
        assert agent_config(base, agent)[1].agent.total_steps == 300
    # 0 (the default, and what a run folder made before the key means): total_steps for all
    plain = load_config("quick", ["agent.total_steps=300"])
    assert agent_config(plain, "agent5-deployable")[1].agent.total_steps == 300
    with pytest.raises(ConfigError, match="agent.finetune_steps"):
        load_config("quick", ["agent.finetune_steps=-1"])


def test_numeric_entropy_settings_are_accepted():
    cfg = load_config("tiny", ["agent.ent_coef=0.1", "agent.target_entropy=-3"])
    assert (cfg.agent.ent_coef, cfg.agent.target_entropy) == ("0.1", "-3")


def test_reproduce_agent_names_follow_the_folder_naming_rule():
    from nbv.stages.agents import agent_config

    # agent4-paper is the folder agent4 (paper is the run's observation)
    cfg = load_config("tiny", ["reproduce.agents=[agent4-paper, agent5-paper]"])
    assert cfg.reproduce.agents == ("agent4-paper", "agent5-paper")
    assert agent_config(cfg, "agent5-paper")[0] == "agent5"
    name, acfg = agent_config(cfg, "agent5-deployable")
    assert name == "agent5-deployable" and acfg.agent.init_from == "agent4-deployable"
    with pytest.raises(ConfigError, match="must come before it"):
        load_config("tiny", ["reproduce.agents=[agent5-deployable, agent4-deployable]"])


def test_the_paper_preset_trains_with_the_papers_settings():
    from nbv import paper

    cfg = load_config("paper")
    for key, value in paper.SAC._asdict().items():
        if hasattr(cfg.agent, key):
            assert getattr(cfg.agent, key) == value, key
    for key, value in paper.CLASSIFIER._asdict().items():
        assert getattr(cfg.classifier, key) == value, key
    assert cfg.dataset.poses == paper.POSES_PER_CLASS
    assert cfg.eval.episodes_per_object == paper.EVAL_EPISODES_PER_OBJECT


def test_the_papers_numbers_have_one_owner_and_no_import_circle():
    import ast
    import subprocess
    import sys

    code = (
        "import sys, nbv.paper, nbv.evaluate.report; "
        "print(sorted(m for m in sys.modules if m.startswith('nbv')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = ast.literal_eval(out.stdout)
    assert "nbv.study" not in loaded  # the report no longer reaches into the study
    assert set(loaded) >= {"nbv.paper", "nbv.evaluate.report"}


def test_every_command_takes_the_same_config_flags():
    from conftest import parser_leaves
    from nbv.cli import build_parser

    for name, p in parser_leaves(build_parser()):
        # the schema, the registry, documents of runs (each has its own config): no config
        if name in ("config keys", "config policies", "results"):
            continue
        flags = {o: a.dest for a in p._actions for o in a.option_strings}
        assert flags.get("--config") == "config", name
        assert flags.get("--set") == "overrides", name  # --set is always KEY=VALUE
        for text in p.format_help().split("options:")[1].splitlines():
            # measured numbers belong in docs/, where they can be dated and kept up to date
            assert not any(u in text for u in (" ms ", " ms)", "steps/s", " s/epoch")), (name, text)
