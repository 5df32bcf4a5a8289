"""The benchmark harness keeps working (its quick mode; the numbers themselves are not asserted)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from nbv.bench.harness import run_bench, sbx_installed, targets
from nbv.config import load_config


def test_bench_quick_mode_produces_every_figure(tmp_path: Path):
    result = run_bench("quick", quick=True, tmp=tmp_path, log=lambda m: None, endurance_steps=30)
    for key in (
        "ik_ms_cold",
        "render_ms_robot_64px",
        "render_ms_objects_224px",
        "classifier_ms_b1_auto",
        "classifier_ms_per_image_b64_bf16",
        "reference_steps_per_s",
        "env_step_ms_robot_reachable",
        "env_reset_ms_robot",
        "env_step_ms_robot_random_mean",
        "env_steps_per_s_robot_1env",
        "env_steps_per_s_objects_1env",
        "env_steps_per_s_robot_2env",
        "env_steps_per_s_robot_2env_batched",
        "env_steps_per_s_robot_1env_reachable",
        "env_steps_per_s_robot_2env_reachable",
        "sac_updates_per_s",
        "training_steps_per_s_objects",
        "training_steps_per_s_robot_1env",
        "training_steps_per_s_robot_2env_subprocess",
        "training_steps_per_s_robot_2env_batched",
        "training_steps_per_s_robot_1env_overlapped",
        "training_steps_per_s_robot_2env_overlapped",
        *(
            (
                "sac_updates_per_s_sbx",
                "training_steps_per_s_robot_1env_sbx",
                "training_steps_per_s_robot_1env_overlapped_sbx",
                "training_steps_per_s_robot_2env_overlapped_sbx",
            )
            if sbx_installed()
            else ()
        ),
        "classifier_training_images_per_s",
        "generation_images_per_s_1worker",
        "generation_images_per_s_2workers",
        "peak_rss_mb",
        "endurance_rss_growth_mb",
        "leaked_pybullet_clients",
    ):
        assert key in result and math.isfinite(result[key]) and result[key] >= 0, key
    assert result["leaked_pybullet_clients"] == 0
    for name, t in result["targets"].items():
        assert {"value", "target", "pass"} <= set(t), name
    json.dumps(result)  # JSON-serialisable as written by `nbv bench --json`


def test_targets_pass_and_fail_as_the_ratios_say():
    cfg = load_config("quick")
    px = cfg.scene.camera.size_px  # the render the env does is the one at the preset's size
    r = {
        "ik_ms_warm": 1.0,
        f"render_ms_robot_{px}px": 2.0,
        f"visible_fraction_ms_robot_{px}px": 2.0,
        "classifier_ms_b1_fp32": 2.0,
        "env_step_ms_robot_reachable": 6.0,
        "env_steps_per_s_robot_1env": 150.0,
        "reference_steps_per_s": 6.0,
        "env_steps_per_s_robot_2env": 200.0,
        "env_steps_per_s_robot_1env_reachable": 100.0,
        "env_steps_per_s_robot_2env_reachable": 170.0,
        "generation_images_per_s_1worker": 100.0,
        "generation_images_per_s_2workers": 190.0,
        "training_steps_per_s_robot_1env": 64.0,
        "training_steps_per_s_robot_2env_subprocess": 90.0,
        "training_steps_per_s_robot_2env_batched": 80.0,
        "training_steps_per_s_robot_1env_overlapped": 95.0,
    }
    t = targets(r, cfg)
    assert t["env_step_over_parts"]["value"] == 6.0 / 5.0 and t["env_step_over_parts"]["pass"]
    assert t["env_speedup_over_reference"]["pass"]  # 25x
    assert not t["two_envs_over_one"]["pass"]  # 1.33x
    assert not t["env_speedup_over_reference_reachable"]["pass"]  # 16.7x
    assert t["two_envs_over_one_reachable"]["pass"]  # 1.7x
    assert t["two_workers_over_one"]["pass"]  # 1.9x
    assert t["training_two_envs_over_one"]["value"] == 90.0 / 64.0
    assert not t["training_two_envs_over_one"]["pass"]  # 1.41x: the better of the two kinds
    r["training_steps_per_s_robot_2env_batched"] = 100.0
    assert targets(r, cfg)["training_two_envs_over_one"]["pass"]  # 1.56x
    assert not t["training_overlapped_over_serial"]["pass"]  # 1.48x
    assert not t["training_overlapped_steps_per_s"]["pass"]  # 95 steps/s
    r["training_steps_per_s_robot_1env_overlapped"] = 97.0
    assert targets(r, cfg)["training_overlapped_over_serial"]["pass"]  # 1.52x
    r["training_steps_per_s_robot_1env_overlapped"] = 100.0
    assert targets(r, cfg)["training_overlapped_steps_per_s"]["pass"]  # the 100
    # issue 29: the fastest loop of all over the serial SB3 one, and its steps/s
    r["training_steps_per_s_robot_1env_overlapped"] = 101.0
    t = targets(r, cfg)
    assert t["training_fastest_over_serial"]["loop"] == "1env_overlapped"
    assert t["training_fastest_over_serial"]["value"] == 101.0 / 64.0
    assert (
        not t["training_fastest_over_serial"]["pass"]
        and not t["training_fastest_steps_per_s"]["pass"]
    )
    assert "sbx_updates_over_sb3" not in t  # not measured without SBX
    r |= {
        "training_steps_per_s_robot_2env_overlapped_sbx": 320.0,
        "sac_updates_per_s": 180.0,
        "sac_updates_per_s_sbx": 540.0,
    }
    t = targets(r, cfg)
    assert t["training_fastest_steps_per_s"]["loop"] == "2env_overlapped_sbx"
    assert t["training_fastest_over_serial"]["pass"] and t["training_fastest_steps_per_s"]["pass"]
    assert t["sbx_updates_over_sb3"]["value"] == 3.0 and t["sbx_updates_over_sb3"]["pass"]


def test_agreement_target_is_about_the_inference_mode_in_use():
    px = load_config("quick").scene.camera.size_px
    r = {
        "ik_ms_warm": 1.0,
        f"render_ms_robot_{px}px": 1.0,
        "classifier_ms_b1_fp32": 1.0,
        "classifier_ms_b1_bf16": 1.0,
        "env_step_ms_robot_reachable": 3.0,
        "env_steps_per_s_robot_1env": 1.0,
        "env_steps_per_s_robot_1env_reachable": 1.0,
        "env_steps_per_s_robot_2env": 1.0,
        "env_steps_per_s_robot_2env_reachable": 1.0,
        "reference_steps_per_s": 1.0,
        "generation_images_per_s_1worker": 1.0,
        "generation_images_per_s_2workers": 1.0,
        "training_steps_per_s_robot_1env": 1.0,
        "training_steps_per_s_robot_2env_subprocess": 1.0,
        "training_steps_per_s_robot_2env_batched": 1.0,
        "training_steps_per_s_robot_1env_overlapped": 1.0,
        "agreement_fp32_vs_reference": 1.0,
        "agreement_bf16_vs_reference": 0.98,
    }
    t = targets(r, load_config("quick"))["agreement_of_the_inference_mode_used"]
    assert t["mode"] == "fp32" and t["pass"]
    t = targets(r, load_config("quick", ["classifier.inference=bf16"]))[
        "agreement_of_the_inference_mode_used"
    ]
    assert t["mode"] == "bf16" and not t["pass"]


def test_bench_cli_arguments_reach_the_harness(monkeypatch, tmp_path: Path):
    import nbv.bench.harness as harness
    from nbv.cli import main

    seen = {}

    def fake_run_bench(config, quick, run, log, endurance_steps, overrides):
        seen.update(
            config=config, quick=quick, run=run, endurance=endurance_steps, overrides=overrides
        )
        return {"targets": {}}

    monkeypatch.setattr(harness, "run_bench", fake_run_bench)
    out = tmp_path / "b.json"
    argv = ["bench", "--quick", "--endurance", "50", "--json", str(out)]
    assert main([*argv, "--set", "scene.camera.size_px=64"]) == 0
    assert seen == {
        "config": "quick",
        "quick": True,
        "run": None,
        "endurance": 50,
        "overrides": ["scene.camera.size_px=64"],
    }
    assert json.loads(out.read_text()) == {"targets": {}}
