"""``nbv bench``: what each part of a step costs on this machine, the first implementation's way of
doing a step measured side by side, and the targets with pass/fail (ratios measured in the same
run, and issue 15's training steps/s).

Every figure is a median over repeats, measured in this process (or in worker processes where the
figure is about parallelism). Nothing here is asserted in unit tests: targets live in the JSON.
"""

from __future__ import annotations

import functools
import os
import resource
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nbv.config import ExperimentConfig, load_config, with_overrides
from nbv.machine import machine_info
from nbv.run import RunLayout


def _median_ms(fn: Callable[..., Any], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


class _Model:
    """A BasicNet predictor for benchmarking: the run's trained one if given, else untrained."""

    @staticmethod
    def make(cfg: ExperimentConfig, n_classes: int, inference: str, run: Path | None) -> Any:
        from nbv.classifier import BasicNet, Predictor

        ckpt = RunLayout(run).classifier("objects").best if run else None
        if ckpt is not None and ckpt.exists():
            return Predictor.from_checkpoint(
                ckpt, device=cfg.classifier.device, inference=inference, threads=1
            )
        net = BasicNet(
            n_classes,
            head=cfg.classifier.head,
            width=cfg.classifier.width,
            image_size_px=cfg.scene.camera.size_px,
        )
        return Predictor(net, device=cfg.classifier.device, inference=inference, threads=1)


def bench_components(cfg: ExperimentConfig, repeats: int, run: Path | None) -> dict[str, Any]:
    """Render, IK and classifier forward, one at a time, at the configured size."""
    import torch

    from nbv.sim.scene import Scene

    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    rng = np.random.default_rng(0)
    with Scene(cfg.scene, mode="robot") as robot, Scene(cfg.scene, mode="objects") as alone:
        robot.set_object(robot.n_classes - 1)
        alone.set_object(alone.n_classes - 1)
        poses = robot.sample_poses(rng, 400)
        reach = [p for p in poses if robot.move_to(p, warm_start=False).reachable][:50]
        it = iter(range(10**9))
        out["ik_ms_cold"] = _median_ms(
            lambda: robot.move_to(reach[next(it) % len(reach)], warm_start=False), repeats
        )
        out["ik_ms_warm"] = _median_ms(
            lambda: robot.move_to(reach[next(it) % len(reach)], warm_start=True), repeats
        )
        robot.move_to(reach[0])
        alone.move_to(reach[0])
        for size in sorted({64, 128, 224, cfg.scene.camera.size_px}):
            for name, scene in (("robot", robot), ("objects", alone)):
                cam = scene.camera
                out[f"render_ms_{name}_{size}px"] = _median_ms(
                    lambda cam=cam, size=size: cam.render(size_px=size), repeats
                )
        size = cfg.scene.camera.size_px
        out[f"render_ms_robot_{size}px_with_mask"] = _median_ms(
            lambda: robot.camera.render(segmentation=True), repeats
        )
        out[f"visible_fraction_ms_robot_{size}px"] = _median_ms(robot.render_both, repeats)
        image = robot.render()
    n = robot.n_classes
    batch = np.repeat(image[None], 64, axis=0)
    for path in ("reference", "fp32", "bf16", "auto"):
        p = _Model.make(cfg, n, path, run)
        out[f"classifier_ms_b1_{path}"] = _median_ms(
            lambda p=p: p.predict_proba(image[None]), repeats
        )
        out[f"classifier_ms_per_image_b64_{path}"] = (
            _median_ms(lambda p=p: p.predict_proba(batch), max(3, repeats // 10)) / 64
        )
        if path == "auto":
            out["classifier_auto_mode"] = p.inference
    return out


def bench_reference_step(cfg: ExperimentConfig, repeats: int) -> dict[str, Any]:
    """A step the way the first implementation did it: 720x720 render resized to 224, the float32
    6272-feature BasicNet at batch 1 without inference mode, one default IK call."""
    import torch
    import torch.nn.functional as F

    from nbv.classifier import BasicNet
    from nbv.classifier.basicnet import preprocess
    from nbv.sim.scene import Scene

    torch.set_num_threads(1)
    with Scene(cfg.scene, mode="robot") as scene:
        scene.set_object(0)
        net = BasicNet(scene.n_classes, head="code", width=1.0, image_size_px=224).eval()
        arm = scene.arm
        assert arm is not None
        poses = scene.sample_poses(np.random.default_rng(1), 64)
        it = iter(range(10**9))

        def step() -> None:
            pose = poses[next(it) % len(poses)]
            sol = scene.world.call(
                "calculateInverseKinematics",
                arm.body,
                arm.ee_link,
                pose[:3].tolist(),
                pose[3:].tolist(),
            )
            arm.set_joint_positions(np.asarray(sol)[arm.arm_dofs])
            scene._place_object(arm.ee_pose())
            img = scene.camera.render(size_px=720).rgb
            x = preprocess(img[None], "cpu")
            x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
            with torch.no_grad():
                torch.softmax(net(x), dim=1)

        ms = _median_ms(step, max(5, repeats // 4))
    return {"reference_step_ms": ms, "reference_steps_per_s": 1e3 / ms}


def reachable_actions(cfg: ExperimentConfig, n: int, seed: int = 0) -> np.ndarray:
    """``n`` absolute-mode actions whose poses the arm reaches from its home pose (so a warm-started
    step, which also tries the home pose, reaches them too): every step on them moves, renders and
    classifies, like most steps of a trained agent."""
    from nbv.env.action_box import ActionBox
    from nbv.sim.scene import Scene

    out: list[np.ndarray] = []
    rng = np.random.default_rng(seed)
    with Scene(with_overrides(cfg, "scene.mode=robot").scene) as scene:
        box = ActionBox(scene.box_lo_m, scene.box_hi_m)
        scene.set_object(0)
        assert scene.arm is not None
        while len(out) < n:
            for pose in scene.sample_poses(rng, 4 * n):
                if scene.arm.clearly_unreachable(pose):
                    continue
                if scene.move_to(pose, warm_start=False, restarts=0).reachable:
                    out.append(box.from_pose(pose))
    return np.stack(out[:n])


def bench_env(
    cfg: ExperimentConfig,
    mode: str,
    n_envs: int,
    steps: int,
    run: Path | None,
    reachable: np.ndarray | None = None,
    batched: bool = False,
    repeats: int = 3,
) -> float:
    """Environment steps per second with ``n_envs`` subprocess envs, on uniformly random actions
    (most of which a robot-mode env refuses cheaply as unreachable) or, if given, on
    ``reachable`` actions (picked at random). ``batched``: a :class:`~nbv.env.BatchedVecEnv`
    (workers render, this process classifies all views in one forward). The median rate of
    ``repeats`` consecutive stretches of ``steps / repeats`` steps."""
    from nbv.env.factory import make_vec_env

    ecfg = with_overrides(cfg, f"scene.mode={mode}")
    vec = make_vec_env(
        ecfg,
        run,
        0,
        n=n_envs,
        kind="batched" if batched else "subprocess",
        classifier=_bench_classifier(ecfg, run),
        monitor=False,
    )
    try:
        vec.reset()
        rng = np.random.default_rng(0)
        if reachable is None:
            actions = rng.uniform(-1, 1, (steps, n_envs, 7)).astype(np.float32)
        else:
            pick = rng.integers(0, len(reachable), (steps, n_envs))
            actions = reachable[pick]
        for a in actions[:5]:
            vec.step(a)
        rates = []
        for part in np.array_split(actions, repeats):  # the median of a few timed stretches
            t = time.perf_counter()
            for a in part:
                vec.step(a)
            rates.append(len(part) * n_envs / (time.perf_counter() - t))
        return float(statistics.median(rates))
    finally:
        vec.close()


def _class_names(cfg: ExperimentConfig) -> list[str]:
    from nbv.objects import ObjectSet

    return list(ObjectSet.from_config(cfg.scene.objects).names)


def _bench_classifier(cfg: ExperimentConfig, run: Path | None) -> Callable[[], Any]:
    """A picklable factory of the benchmark's classifier (the run's M(S_objects), else an
    untrained BasicNet of the same shape)."""
    return functools.partial(
        _Model.make, cfg, len(_class_names(cfg)), cfg.classifier.inference, run
    )


def _one_env(cfg: ExperimentConfig, run: Path | None, seed: int = 0) -> Any:
    """One env in this process with the benchmark's classifier, reset with ``seed``."""
    from nbv.env.factory import make_env_fn

    return make_env_fn(cfg, run, seed, classifier=_bench_classifier(cfg, run), monitor=False)()


def bench_agreement(cfg: ExperimentConfig, run: Path) -> dict[str, Any]:
    """Arg-max agreement of each inference fast path with float32 on the run's test images
    (both sets' test splits: the model meets both in the study)."""
    from nbv.classifier import Predictor, agreement
    from nbv.data.generate import load_image_set

    parts = []
    for name in ("objects", "robot"):
        data = load_image_set(run, name, cfg)
        parts.append(np.asarray(data.images.take(data.indices("test"))[:]))
    images = np.concatenate(parts)
    ckpt = RunLayout(run).classifier("objects").best
    ref = Predictor.from_checkpoint(ckpt, device="cpu", inference="reference", threads=1)
    out: dict[str, Any] = {"agreement_test_images": len(images)}
    for path in ("fp32", "bf16"):
        out[f"agreement_{path}_vs_reference"] = agreement(
            Predictor.from_checkpoint(ckpt, device="cpu", inference=path, threads=1), ref, images
        )
    return out


def bench_env_step_breakdown(
    cfg: ExperimentConfig, steps: int, run: Path | None, reachable: np.ndarray
) -> dict[str, float]:
    """One env in this process, robot mode, on ``reachable`` actions (each step then moves,
    renders and classifies), in episodes of ``env.steps_per_episode`` steps as in training (an
    episode's bookkeeping grows with its views): median step time, to set beside the sum of its
    parts, and median reset time (the start-pose search, its render and forward), timed apart.
    Also the mean step time on uniformly random actions, of which most are refused as
    unreachable."""
    env = _one_env(with_overrides(cfg, "scene.mode=robot"), run)
    per_episode = cfg.env.steps_per_episode

    def seconds(fn: Callable[..., Any], *args: Any) -> float:
        t = time.perf_counter()
        fn(*args)
        return time.perf_counter() - t

    try:
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        step_s: list[float] = []
        reset_s: list[float] = []
        for i in range(steps + 2):  # the first two warm up
            if i and i % per_episode == 0:
                reset_s.append(seconds(env.reset))
            step_s.append(seconds(env.step, reachable[i % len(reachable)]))
        if not reset_s:  # episodes longer than the run: time one reset all the same
            reset_s.append(seconds(env.reset))
        random_s = 0.0
        for i in range(steps):
            if i % per_episode == 0:
                env.reset()  # not timed: the mean is of steps, as above
            random_s += seconds(env.step, rng.uniform(-1, 1, 7))
    finally:
        env.close()
    return {
        "env_step_ms_robot_reachable": 1e3 * statistics.median(step_s[2:]),
        "env_reset_ms_robot": 1e3 * statistics.median(reset_s),
        "env_step_ms_robot_random_mean": 1e3 * random_s / steps,
    }


def sbx_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("sbx") is not None


def bench_sac(cfg: ExperimentConfig, updates: int, backend: str = "sb3") -> float:
    """SAC gradient updates per second (the paper's [64, 64] net, batch 256) on a filled buffer,
    one ``train(gradient_steps=1)`` call per update as the training loop makes them, with
    ``backend``'s SAC (``agent.backend``: sb3 or sbx): the median of 5 stretches."""
    import gymnasium as gym
    import torch

    from nbv.agent.backend import algo_class

    torch.set_num_threads(1)
    obs_dim = 8

    class NullEnv(gym.Env):  # the paper's observation and action sizes, no simulation
        observation_space = gym.spaces.Box(-2, 2, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (7,), np.float32)

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[np.ndarray, dict[str, Any]]:
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

    model = algo_class(backend, False)(
        "MlpPolicy",
        NullEnv(),
        batch_size=cfg.agent.batch_size,
        policy_kwargs={"net_arch": list(cfg.agent.net_arch)},
        device="cpu",
        learning_starts=0,
        seed=0,
    )
    buf = model.replay_buffer
    assert buf is not None
    rng = np.random.default_rng(0)
    for _ in range(2000):
        buf.add(
            rng.normal(size=(1, obs_dim)),
            rng.normal(size=(1, obs_dim)),
            rng.uniform(-1, 1, (1, 7)),
            np.zeros(1),
            np.zeros(1),
            [{}],
        )
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, []))
    for _ in range(5):  # SBX compiles its update at the first call
        model.train(gradient_steps=1, batch_size=cfg.agent.batch_size)
    per_stretch, rates = max(1, updates // 5), []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(per_stretch):
            model.train(gradient_steps=1, batch_size=cfg.agent.batch_size)
        rates.append(per_stretch / (time.perf_counter() - t))
    return float(statistics.median(rates))


def bench_generation(cfg: ExperimentConfig, tmp: Path, workers: int) -> float:
    """Image-set generation, images per second, with ``workers`` processes (both sets)."""
    from nbv.data.generate import generate_image_sets

    n_cls = 18 if cfg.scene.objects.count == 0 else cfg.scene.objects.count
    g = with_overrides(
        cfg,
        f"dataset.poses={max(10, 8 * workers * max(1, cfg.dataset.chunk_size // n_cls))}",
        f"dataset.workers={workers}",
    )
    run = tmp / f"gen{workers}"
    # warm the worker start-up out of the measurement: time only the chunks
    t = time.perf_counter()
    manifest = generate_image_sets(g, run)
    seconds = time.perf_counter() - t
    n_images = manifest.images_per_set * len(manifest.sets)
    return n_images / seconds


def bench_classifier_training(cfg: ExperimentConfig, images: int) -> float:
    """Classifier training throughput (images/s) on synthetic images at the configured size."""
    import tempfile

    import torch

    from nbv.classifier import train_classifier

    torch.set_num_threads(cfg.classifier.threads or (os.cpu_count() or 1))
    size = cfg.scene.camera.size_px
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (images, size, size, 3), dtype=np.uint8)
    y = np.arange(images) % 3
    c = with_overrides(cfg, "classifier.epochs=2", "classifier.patience=0").classifier
    with tempfile.TemporaryDirectory() as d:
        res = train_classifier(x, y, x[:32], y[:32], 3, c, Path(d), seed=0, log=lambda m: None)
    return 2 * images / res.seconds


def bench_training_loop(
    cfg: ExperimentConfig,
    steps: int,
    run: Path | None,
    mode: str = "objects",
    n_envs: int = 1,
    kind: str = "subprocess",
    backend: str = "sb3",
    overlap: bool = False,
) -> float:
    """SAC training env steps/s end to end (env steps + updates), with the paper's one gradient
    update per env step: ``n_envs`` envs (``kind`` subprocess or batched, as ``agent.n_envs`` /
    ``agent.vec_env``) and ``gradient_steps = n_envs`` per call, so the envs step at once while
    the updates stay one per step. ``backend``: whose SAC (``agent.backend``: sb3 or sbx).
    ``overlap``: as ``agent.overlap`` (the envs step in workers while the update runs)."""
    import torch

    from nbv.agent.backend import algo_class
    from nbv.env.factory import make_vec_env

    torch.set_num_threads(1)
    sac = algo_class(backend, overlap)
    ecfg = with_overrides(cfg, f"scene.mode={mode}", f"agent.overlap={str(overlap).lower()}")
    vec = make_vec_env(
        ecfg, run, 0, n=n_envs, kind=kind, classifier=_bench_classifier(ecfg, run), monitor=False
    )
    try:
        a = cfg.agent
        model = sac(
            "MlpPolicy",
            vec,
            batch_size=a.batch_size,
            learning_starts=50,
            gradient_steps=n_envs,
            policy_kwargs={"net_arch": list(a.net_arch)},
            device="cpu",
            seed=0,
        )
        model.learn(60)
        t = time.perf_counter()
        done = model.num_timesteps
        model.learn(steps, reset_num_timesteps=False)
        if overlap:
            model.flush()  # the last step's update, in the time
        return float((model.num_timesteps - done) / (time.perf_counter() - t))
    finally:
        vec.close()


#: the training loops nbv bench times (key suffix: n_envs, vec env kind, backend, overlap),
#: each with one gradient update per env step
TRAINING_LOOPS = {
    "1env": (1, "subprocess", "sb3", False),
    "2env_subprocess": (2, "subprocess", "sb3", False),
    "2env_batched": (2, "batched", "sb3", False),
    "1env_overlapped": (1, "subprocess", "sb3", True),
    "2env_overlapped": (2, "subprocess", "sb3", True),
    "1env_sbx": (1, "subprocess", "sbx", False),
    "1env_overlapped_sbx": (1, "subprocess", "sbx", True),
    "2env_overlapped_sbx": (2, "subprocess", "sbx", True),
}


def bench_endurance(cfg: ExperimentConfig, steps: int, run: Path | None) -> dict[str, Any]:
    """``steps`` env steps in one process (objects mode, so that 100,000 steps take minutes, not
    half an hour): memory growth, and PyBullet clients left connected after 20 envs were made and
    closed."""
    from nbv.sim.world import import_pybullet

    def rss_mb() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    env = _one_env(with_overrides(cfg, "scene.mode=objects"), run)
    rng = np.random.default_rng(0)
    samples = []
    t = time.perf_counter()
    try:
        for i in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7))
            if term or trunc:
                env.reset()
            if i % max(1, steps // 20) == 0:
                samples.append(rss_mb())
    finally:
        env.close()
    seconds = time.perf_counter() - t
    p = import_pybullet()
    ids = []
    for k in range(20):
        e = _one_env(with_overrides(cfg, "scene.mode=objects"), run, k)
        ids.append(e.unwrapped.scene.world.id if hasattr(e, "unwrapped") else e.scene.world.id)
        e.close()
    leaked = sum(1 for i in ids if p.isConnected(physicsClientId=i))
    return {
        "endurance_steps": steps,
        "endurance_steps_per_s": steps / seconds,
        "endurance_rss_mb_first": samples[1] if len(samples) > 1 else samples[0],
        "endurance_rss_mb_last": rss_mb(),
        "endurance_rss_growth_mb": rss_mb() - (samples[1] if len(samples) > 1 else samples[0]),
        "leaked_pybullet_clients": leaked,
    }


def run_bench(
    config: str = "quick",
    quick: bool = False,
    run: Path | None = None,
    tmp: Path | None = None,
    log: Callable[[str], Any] = print,
    endurance_steps: int = 0,
    overrides: Sequence[str] = (),
) -> dict[str, Any]:
    """Everything; ``quick`` = few repeats (a smoke test that the harness works, not a measurement).
    ``overrides``: KEY=VALUE on top of ``config``, as ``--set``."""
    import tempfile

    # the env benchmarks' actions (uniform, reachable) are poses: a preset with delta actions
    # (quick) is measured with them read as poses
    cfg = with_overrides(load_config(config, list(overrides)), "env.action_mode=absolute")
    if quick:
        cfg = with_overrides(cfg, "scene.objects.count=3", "dataset.chunk_size=16")
    reps = 5 if quick else 50
    env_steps = 10 if quick else 600
    result: dict[str, Any] = {
        "config": config,
        "overrides": list(overrides),
        "quick": quick,
        "size_px": cfg.scene.camera.size_px,
        "view": cfg.scene.camera.view,
        "machine": machine_info(),
    }
    log("bench: components")
    result.update(bench_components(cfg, reps, run))
    log("bench: reference step (720 px render, 224 px fp32 CNN, one IK call)")
    result.update(bench_reference_step(cfg, reps))
    log("bench: environment")
    reach = reachable_actions(cfg, 16 if quick else 64)
    result.update(bench_env_step_breakdown(cfg, env_steps, run, reach))
    for mode in ("robot", "objects"):
        result[f"env_steps_per_s_{mode}_1env"] = bench_env(cfg, mode, 1, env_steps, run)
    result["env_steps_per_s_robot_2env"] = bench_env(cfg, "robot", 2, env_steps, run)
    result["env_steps_per_s_robot_2env_batched"] = bench_env(
        cfg, "robot", 2, env_steps, run, batched=True
    )
    for n in (1, 2):
        result[f"env_steps_per_s_robot_{n}env_reachable"] = bench_env(
            cfg, "robot", n, env_steps, run, reach
        )
    log("bench: SAC updates (stable-baselines3, SBX)")
    updates = 20 if quick else 500
    result["sac_updates_per_s"] = bench_sac(cfg, updates)
    sbx = sbx_installed()
    if sbx:
        result["sac_updates_per_s_sbx"] = bench_sac(cfg, updates, "sbx")
    log("bench: SAC training loop")
    result["training_steps_per_s_objects"] = bench_training_loop(cfg, 40 if quick else 500, run)
    train_steps = 40 if quick else 1000
    for key, (n, kind, backend, overlap) in TRAINING_LOOPS.items():
        if backend == "sbx" and not sbx:
            continue
        result[f"training_steps_per_s_robot_{key}"] = bench_training_loop(
            cfg, train_steps, run, "robot", n, kind, backend, overlap
        )
    log("bench: classifier training")
    result["classifier_training_images_per_s"] = bench_classifier_training(
        cfg, 64 if quick else 512
    )
    log("bench: image-set generation")
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        result["generation_images_per_s_1worker"] = bench_generation(cfg, Path(d), 1)
        result["generation_images_per_s_2workers"] = bench_generation(cfg, Path(d), 2)
    if run is not None and RunLayout(run).classifier("objects").best.exists():
        log("bench: fast-path agreement on the run's test set")
        result.update(bench_agreement(load_config(str(RunLayout(run).config)), run))
    if endurance_steps:
        log(f"bench: endurance ({endurance_steps} env steps)")
        result.update(bench_endurance(cfg, endurance_steps, run))
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["targets"] = targets(result, cfg)
    return result


def targets(r: dict[str, Any], cfg: ExperimentConfig) -> dict[str, Any]:
    """The performance targets as ratios measured in this run, each with pass/fail."""
    size = cfg.scene.camera.size_px
    # what the env renders per step: two renders with masks for the visible fraction, else one
    # plain render (no segmentation buffer)
    render_key = (
        f"visible_fraction_ms_robot_{size}px"
        if cfg.env.visible_fraction
        else f"render_ms_robot_{size}px"
    )
    parts = r["ik_ms_warm"] + r[render_key] + r[f"classifier_ms_b1_{cfg.classifier.inference}"]
    loops = {k: v for k, v in r.items() if k.startswith("training_steps_per_s_robot_")}
    fastest_key = max(loops, key=loops.__getitem__)
    fastest = loops[fastest_key]
    fastest_key = fastest_key.removeprefix("training_steps_per_s_robot_")
    out = {
        "env_step_over_parts": {
            "value": r["env_step_ms_robot_reachable"] / parts,
            "target": "<= 1.25",
            "about": "robot-mode step on reachable actions / (warm IK + render + forward)",
        },
        # robot mode on uniformly random actions (an untrained agent: most poses are refused
        # without a render) and on reachable ones (every step moves, renders and classifies)
        "env_speedup_over_reference": {
            "value": r["env_steps_per_s_robot_1env"] / r["reference_steps_per_s"],
            "target": ">= 20",
            "about": "1 env, uniformly random actions (most refused without a render)",
        },
        "env_speedup_over_reference_reachable": {
            "value": r["env_steps_per_s_robot_1env_reachable"] / r["reference_steps_per_s"],
            "target": ">= 20",
            "about": "1 env, reachable actions: every step moves, renders and classifies",
        },
        "two_envs_over_one": {
            "value": r["env_steps_per_s_robot_2env"] / r["env_steps_per_s_robot_1env"],
            "target": ">= 1.6",
            "about": "2 subprocess envs, random actions: steps of ~0.3 and ~6 ms in lock-step",
        },
        "two_envs_over_one_reachable": {
            "value": r["env_steps_per_s_robot_2env_reachable"]
            / r["env_steps_per_s_robot_1env_reachable"],
            "target": ">= 1.6",
            "about": "2 subprocess envs, reachable actions",
        },
        # issue 15: robot-mode SAC at >= 100 steps/s on a 2-core machine, where one env and its
        # updates in series gave ~64: two envs step at once while the updates stay one per step
        "training_two_envs_over_one": {
            "value": max(
                r["training_steps_per_s_robot_2env_subprocess"],
                r["training_steps_per_s_robot_2env_batched"],
            )
            / r["training_steps_per_s_robot_1env"],
            "target": ">= 1.5",
            "about": "robot-mode SAC training steps/s, 2 envs + 2 updates per call over 1 env",
        },
        # the same target for agent.overlap: one env stepping in a worker while this process
        # makes the previous step's update
        "training_overlapped_over_serial": {
            "value": r["training_steps_per_s_robot_1env_overlapped"]
            / r["training_steps_per_s_robot_1env"],
            "target": ">= 1.5",
            "about": "robot-mode SAC training steps/s, 1 env with agent.overlap over 1 env serial",
        },
        # issue 15's own number, in steps/s: machine-dependent, so compare it on one machine
        # (docs/PERFORMANCE.md has it for several); the ratio above is the machine-free form
        "training_overlapped_steps_per_s": {
            "value": r["training_steps_per_s_robot_1env_overlapped"],
            "target": ">= 100",
            "about": "robot-mode SAC training steps/s, 1 env with agent.overlap (one update per step)",
        },
        # issue 29: the fastest loop (one update per env step) against today's serial SB3 loop
        "training_fastest_over_serial": {
            "value": fastest / r["training_steps_per_s_robot_1env"],
            "target": ">= 2.5",
            "about": f"robot-mode SAC training steps/s, the fastest loop ({fastest_key}) over "
            "1 env serial with stable-baselines3",
            "loop": fastest_key,
        },
        "training_fastest_steps_per_s": {
            "value": fastest,
            "target": ">= 300",
            "about": f"robot-mode SAC training steps/s, the fastest loop ({fastest_key}); "
            "machine-dependent",
            "loop": fastest_key,
        },
        "two_workers_over_one": {
            "value": r["generation_images_per_s_2workers"] / r["generation_images_per_s_1worker"],
            "target": ">= 1.7",
            "about": "image-set generation, images/s",
        },
    }
    if "sac_updates_per_s_sbx" in r:
        out["sbx_updates_over_sb3"] = {
            "value": r["sac_updates_per_s_sbx"] / r["sac_updates_per_s"],
            "target": ">= 2",
            "about": "SAC updates/s ([64, 64], batch 256, one per call), SBX over stable-baselines3",
        }
    # a fast path may be used only where it agrees with float32: the mode the env and the
    # evaluation use (classifier.inference) must; the others are reported beside it
    used = cfg.classifier.inference
    if used == "auto":
        used = r.get("classifier_auto_mode", "fp32")
    if f"agreement_{used}_vs_reference" in r:
        out["agreement_of_the_inference_mode_used"] = {
            "value": r[f"agreement_{used}_vs_reference"],
            "target": ">= 0.999",
            "about": "arg-max agreement with float32 on the run's test images",
            "mode": used,
        }
    for v in out.values():
        op, bound = str(v["target"]).split()
        v["pass"] = (
            bool(v["value"] <= float(bound)) if op == "<=" else bool(v["value"] >= float(bound))
        )
    return out
