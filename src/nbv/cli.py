"""The ``nbv`` command: one thin command per stage.

Each command parses its arguments, loads and validates the config (before any work), calls one
library function and prints where the results went. Errors the user can fix are printed as one
line on stderr with exit code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nbv.errors import NbvError

Handler = Callable[[argparse.Namespace], int | None]


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line on stderr (``nbv: error: ...``, exit code 2), like every other
    error the user can fix; the usage text stays available through ``--help``."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"nbv: error: {message} (see: {self.prog} --help)\n")


def add_set_argument(
    p: argparse.ArgumentParser,
    help: str = "override one config value, e.g. --set scene.camera.size_px=96 (repeatable)",
) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``, as every command has it (also
    used by the dev tools)."""
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help
    )


def _load(args: argparse.Namespace, default: str = "quick"):  # type: ignore[no-untyped-def]
    from nbv.config import load_config

    return load_config(args.config or default, args.overrides)


# ----------------------------------------------------------------------------- config
def cmd_config_show(args: argparse.Namespace) -> None:
    import yaml

    from nbv.config import to_dict

    print(yaml.safe_dump(to_dict(_load(args)), sort_keys=False), end="")


def cmd_config_keys(args: argparse.Namespace) -> None:
    from nbv.config import describe, preset_names

    print("\n".join(describe()))
    print(f"# presets: {', '.join(preset_names())}")


# ----------------------------------------------------------------------------- objects
def cmd_objects_export(args: argparse.Namespace) -> None:
    import dataclasses

    from nbv.objects import ObjectSet, export_object_set

    cfg = _load(args)
    objects = ObjectSet.from_config(dataclasses.replace(cfg.scene.objects, set=args.objects))
    paths = export_object_set(objects, Path(args.out))
    print(f"wrote {len(paths)} STL files (metres) to {args.out}")


# ----------------------------------------------------------------------------- scene
def _scene_config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from nbv.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "size", None):
        overrides.append(f"scene.camera.size_px={args.size}")
    if getattr(args, "mode", None):
        overrides.append(f"scene.mode={args.mode}")
    if getattr(args, "view", None):
        overrides.append(f"scene.camera.view={args.view}")
    return load_config(args.config or "quick", overrides)


def cmd_scene_render(args: argparse.Namespace) -> None:
    import numpy as np

    from nbv.imageio import save_png
    from nbv.sim.scene import Scene
    from nbv.sim.sheet import resolve_object, view_record

    cfg = _scene_config(args)
    if (args.pose is None) == (args.random is None):
        raise NbvError("scene render: give exactly one of --pose X Y Z QX QY QZ QW or --random N")
    if args.random is not None and args.random < 1:
        raise NbvError(f"--random: invalid value {args.random} (allowed: an integer >= 1)")
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise NbvError(f"--out: invalid value {args.out!r} (allowed: a .png file name)")
    with Scene(cfg.scene) as scene:
        scene.set_object(resolve_object(scene.object_set.names, args.object))
        if args.pose is not None:
            poses = np.array([args.pose], dtype=np.float64)
        else:
            poses = scene.sample_poses(np.random.default_rng(args.seed), args.random)
        for i, pose in enumerate(poses):
            view = scene.view(pose, warm_start=False)
            path = out if len(poses) == 1 else out.with_name(f"{out.stem}_{i:03d}{out.suffix}")
            save_png(path, view.image)
            if args.info:
                print(json.dumps({"file": str(path), **view_record(view)}))
    if not args.info:
        print(f"wrote {len(poses)} image(s) to {out.parent or '.'}", file=sys.stderr)


def cmd_scene_grid(args: argparse.Namespace) -> None:
    from nbv.sim.sheet import contact_sheet

    if args.poses < 1:
        raise NbvError(f"--poses: invalid value {args.poses} (allowed: an integer >= 1)")
    cfg = _scene_config(args)  # validates --size as scene.camera.size_px
    path = contact_sheet(
        cfg.scene, Path(args.out), n_poses=args.poses, seed=args.seed, size_px=args.size
    )
    print(f"wrote the contact sheet to {path}")


# ----------------------------------------------------------------------------- pipeline stages
def _run(args: argparse.Namespace, config: str | None = None):  # type: ignore[no-untyped-def]
    """Open the run folder; a new one is remembered so that :func:`main` can undo it when the
    command fails before writing anything else."""
    from nbv.run import RunLayout, RunLock, open_run

    run = Path(args.run)
    if not RunLayout(run).config.exists():
        args.new_run = (run, run.exists())
    # locked before open_run may write its config (released by main() when the command ends)
    args.lock = RunLock(run) if run.is_dir() else None
    opened = open_run(run, config if config is not None else args.config, args.overrides)
    args.lock = args.lock or RunLock(run)
    return opened


def cmd_dataset_generate(args: argparse.Namespace) -> None:
    from nbv.run import RunLayout
    from nbv.stages.images import generate_dataset

    run, cfg = _run(args)
    m = generate_dataset(cfg, run)
    r = m.resampled
    print(
        f"image sets {', '.join(m.sets)}: {m.poses} poses x {len(m.class_names)} classes at "
        f"{m.size_px} px in {RunLayout(run).images} (resampled: {r['unreachable']} unreachable, "
        f"{r['out_of_view']} out of view, {r['occluded']} occluded)"
    )


def cmd_dataset_export_png(args: argparse.Namespace) -> None:
    from nbv.data.generate import export_png

    run, cfg = _run(args)
    n = export_png(run, cfg, Path(args.out), tuple(args.sets) if args.sets else None)
    print(f"wrote {n} PNG files to {args.out} (<set>/<split>/<class>/*.png)")


def cmd_classifier_train(args: argparse.Namespace) -> None:
    from nbv.paper import MODEL_LABELS
    from nbv.run import RunLayout
    from nbv.stages.classifiers import train_model

    run, cfg = _run(args)
    for model in args.model:
        res = train_model(cfg, run, model)
        print(
            f"{MODEL_LABELS[model]}: best validation accuracy {100 * res.best_val_accuracy:.2f} % "
            f"(epoch {res.best_epoch}) -> {RunLayout(run).classifier(model).best}"
        )


def cmd_classifier_evaluate(args: argparse.Namespace) -> None:
    from nbv.run import RunLayout
    from nbv.stages.classifiers import evaluate_classifiers

    run, cfg = _run(args)
    evaluate_classifiers(cfg, run)
    layout = RunLayout(run)
    print(layout.accuracy_md.read_text(), end="")
    print(f"tables, confusion matrices and UMAP figures in {layout.classifiers}")


def cmd_agent_train(args: argparse.Namespace) -> None:
    from nbv.run import RunLayout
    from nbv.stages.agents import train_agent

    run, cfg = _run(args)
    s = train_agent(cfg, run, args.agent, args.observation, args.n_envs)
    print(
        f"agent {s.agent}: {s.steps} steps ({s.steps_per_second_this_call} steps/s this call), "
        f"validation mean C_diff final {s.final_validation_mean_cdiff:+.3f}, best model "
        f"{s.best_validation_mean_cdiff:+.3f} (picked by {s.select_by}) -> "
        f"{RunLayout(run).agent(s.agent).dir}"
    )


def cmd_evaluate(args: argparse.Namespace) -> None:
    from nbv.run import RunLayout
    from nbv.stages.evaluation import evaluate_agent

    run, cfg = _run(args)
    s = evaluate_agent(cfg, run, args.agent)
    print(
        f"{'policy':<12} {'deployable':>10} {'new views':>9} {'best C_diff':>11} {'acc start':>9} "
        f"{'acc fused':>9} {'acc conf.':>9} {'acc best(oracle)':>16}"
    )
    for p, h in s.policies.items():
        print(
            f"{p:<12} {'yes' if h.deployable else 'no':>10} {h.new_views_per_episode:>9.1f} "
            f"{h.cdiff['best']:>+11.3f} {100 * h.accuracy_start_view:>8.1f}% "
            f"{100 * h.accuracy_fused:>8.1f}% {100 * h.accuracy_most_confident:>8.1f}% "
            f"{100 * h.accuracy_best_pose_oracle:>15.1f}%"
        )
    best = s.strongest_baseline
    if best and best in s.agent_minus_policy_fused:
        d = s.agent_minus_policy_fused[best]
        print(
            f"strongest label-free baseline: {best}; agent minus it after {s.steps} actions "
            f"{100 * d['difference']:+.1f} points [{100 * d['ci95'][0]:+.1f}, "
            f"{100 * d['ci95'][1]:+.1f}] (paired)"
        )
    print(f"per-step tables, metrics and figures in {RunLayout(run).evaluation(s.agent).dir}")


def cmd_config_policies(args: argparse.Namespace) -> None:
    from nbv.policies import POLICIES

    print("| policy | what it knows | renders / action | IK checks / action | what it does |")
    print("|---|---|---|---|---|")
    for name, cls in POLICIES.items():
        k = cls.knowledge(args.observation)
        used = [f for f, v in k._asdict().items() if v]
        knows = "deployable" if k.deployable else "uses " + ", ".join(used)
        print(
            f"| {name} | {knows} | {cls.cost.renders} | {cls.cost.ik_checks} | {cls.description} |"
        )


def cmd_report(args: argparse.Namespace) -> None:
    from nbv.evaluate.report import write_report

    run, _ = _run(args)
    md, page = write_report(run, [Path(p) for p in args.seeds])
    print(f"wrote {md} and {page}")


def cmd_results(args: argparse.Namespace) -> None:
    from nbv.evaluate.results_doc import results_markdown
    from nbv.io import atomic_write_text

    command = "nbv results --runs " + " ".join(args.runs) + f" --out {args.out}"
    figures, prefix = Path(args.out).parent / "results", f"{Path(args.out).stem}-study"
    digests = figures / "digests"
    text = results_markdown([Path(r) for r in args.runs], command, figures, prefix, digests)
    atomic_write_text(args.out, text)
    print(f"wrote {args.out} (figures: {figures}; the run folders' digests: {digests})")


def cmd_reproduce(args: argparse.Namespace) -> None:
    from nbv.run import RunLayout
    from nbv.study import default_jobs, reproduce

    args.run = args.run or f"runs/{Path(args.config or 'quick').stem}"
    stored = RunLayout(Path(args.run)).config.exists()
    # a run folder keeps its config; a --config given for it must agree (open_run checks)
    run, cfg = _run(args, args.config or (None if stored else "quick"))
    jobs = args.jobs or default_jobs(cfg)
    md, page = reproduce(cfg, run, jobs, args.reuse)
    print(f"study finished: {md} and {page}")


def cmd_sweep(args: argparse.Namespace) -> None:
    from nbv.config import load_config
    from nbv.errors import ConfigError
    from nbv.study import default_jobs, sweep

    cfg = load_config(args.config or "quick", args.overrides)  # checked before any work
    if len(set(args.seeds)) != len(args.seeds):
        raise ConfigError(f"--seeds: invalid value {args.seeds} (allowed: different seeds)")
    if args.local_sequential:
        if args.address is not None:
            raise ConfigError(
                f"--address: invalid value {args.address!r} with --local-sequential (allowed: "
                "only without it, to run the seeds on that Ray cluster)"
            )
        md, page = sweep(
            args.config or "quick",
            args.overrides,
            Path(args.runs),
            args.seeds,
            args.jobs or default_jobs(cfg),
            args.reuse,
        )
    else:
        if args.jobs:
            raise ConfigError(
                f"--jobs: invalid value {args.jobs} with Ray (allowed: only with "
                "--local-sequential; on Ray each stage's CPU and GPU request decides what runs "
                "at once)"
            )
        from nbv.ray_sweep import ray_sweep  # checks that Ray is there and --address first

        md, page = ray_sweep(
            args.config or "quick",
            args.overrides,
            Path(args.runs),
            args.seeds,
            args.address,
            args.reuse,
        )
    print(f"sweep finished: {md} and {page}")


def cmd_bench(args: argparse.Namespace) -> None:
    from nbv.bench.harness import run_bench
    from nbv.io import atomic_write_json

    result = run_bench(
        args.config or "quick",
        quick=args.quick,
        run=Path(args.run) if args.run else None,
        log=lambda m: print(m, file=sys.stderr),
        endurance_steps=args.endurance,
        overrides=args.overrides,
    )
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}", file=sys.stderr)
    print(json.dumps(result["targets"], indent=2))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"invalid value {text!r} (allowed: an integer >= 1)")
    return value


# ----------------------------------------------------------------------------- the commands
@dataclass(frozen=True)
class Arg:
    """One flag of a command: ``argparse.add_argument``'s names and keywords."""

    names: tuple[str, ...]
    kwargs: dict[str, Any]


def arg(*names: str, **kwargs: Any) -> Arg:
    return Arg(names, kwargs)


@dataclass(frozen=True)
class ConfigArgs:
    """``--config`` (a preset or YAML file; ``aliases``: other names of the same flag) and
    ``--set KEY=VALUE``, which every command that reads a config has."""

    help: str = "preset name or YAML file (default: quick)"
    aliases: tuple[str, ...] = ()

    def add_to(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", *self.aliases, dest="config", default=None, help=self.help)
        add_set_argument(p)


CONFIG = ConfigArgs()
#: a run folder and its config
RUN = (
    arg("--run", required=True, help="run folder (created on first use; holds config.yaml)"),
    CONFIG,
)
VIEW = arg(
    "--view",
    choices=["full", "hand"],
    default=None,
    help="the camera's whole frame or the window around the hand (default: the config's)",
)
OBSERVATION = ["paper", "paper_code", "deployable"]


@dataclass(frozen=True)
class Command:
    """One command: ``name`` is its words (``"classifier train"``, ``"evaluate"``), ``args``
    its flags in ``--help``'s order."""

    name: str
    handler: Handler
    help: str
    args: tuple[Arg | ConfigArgs, ...] = ()


#: the command groups (``nbv <group> <command>``) and what each is for
GROUPS = {
    "config": "show configurations and their keys",
    "objects": "the TEOS L1 object sets",
    "scene": "render the scene",
    "dataset": "the image sets S_objects and S_robot",
    "classifier": "BasicNet classifiers M(S_objects), M(S_robot), M_pre(S_robot)",
    "agent": "SAC agents of the paper (agent1..agent5)",
}

#: every command of ``nbv``, declared once: adding a flag is one ``arg(...)`` in its row
COMMANDS: tuple[Command, ...] = (
    Command("config show", cmd_config_show, "print the resolved config as YAML", (CONFIG,)),
    Command("config keys", cmd_config_keys, "list every config key with its default and meaning"),
    Command(
        "config policies",
        cmd_config_policies,
        "the policies eval.policies allows: what each knows, costs and does (Markdown)",
        (
            arg(
                "--observation",
                choices=OBSERVATION,
                default="deployable",
                help="the agent's observation (what it knows depends on it)",
            ),
        ),
    ),
    Command(
        "objects export",
        cmd_objects_export,
        "write one binary STL (metres) per class",
        (
            arg(
                "--objects",
                default="objects",
                help="the object set: objects | distractors | complete | a mesh folder "
                "(default: objects)",
            ),
            arg("--out", required=True, help="output folder"),
            CONFIG,
        ),
    ),
    Command(
        "scene render",
        cmd_scene_render,
        "render the object (held by the arm or alone) at given or random poses",
        (
            arg("--mode", choices=["robot", "objects"], default=None),
            arg("--object", default="0", help="class name (Object_03) or index"),
            arg("--pose", type=float, nargs=7, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW")),
            arg("--random", type=int, metavar="N", help="N random poses in the action box"),
            arg("--seed", type=int, default=0),
            arg("--size", type=int, default=None, help="image size in pixels"),
            VIEW,
            arg("--out", required=True, help="PNG file (numbered when --random N > 1)"),
            arg("--info", action="store_true", help="print one JSON line per image"),
            CONFIG,
        ),
    ),
    Command(
        "scene grid",
        cmd_scene_grid,
        "contact sheet of every object, both modes, same poses",
        (
            arg("--out", required=True),
            arg("--poses", type=int, default=4),
            arg("--seed", type=int, default=0),
            arg("--size", type=int, default=96),
            VIEW,
            CONFIG,
        ),
    ),
    Command(
        "dataset generate",
        cmd_dataset_generate,
        "render the image sets (parallel, resumable)",
        RUN,
    ),
    Command(
        "dataset export-png",
        cmd_dataset_export_png,
        "write <set>/<split>/<class>/*.png (ImageFolder layout)",
        (
            *RUN,
            arg("--out", required=True),
            arg("--sets", nargs="*", choices=["objects", "robot"]),
        ),
    ),
    Command(
        "classifier train",
        cmd_classifier_train,
        "train one or more models (resumable)",
        (
            arg("--model", nargs="+", choices=["objects", "robot", "robot_pre"], required=True),
            *RUN,
        ),
    ),
    Command(
        "classifier evaluate",
        cmd_classifier_evaluate,
        "accuracy table, confusion matrices, UMAP figures",
        RUN,
    ),
    Command(
        "agent train",
        cmd_agent_train,
        "train (or resume) one agent",
        (
            arg("--agent", required=True, help="agent1 .. agent5 (the paper's table)"),
            arg(
                "--n-envs",
                type=int,
                default=None,
                help="parallel environments (subprocesses); default agent.n_envs",
            ),
            arg(
                "--observation",
                choices=OBSERVATION,
                default=None,
                help="observation (default: the preset's, paper); others train under "
                "<agent>-<observation>",
            ),
            *RUN,
        ),
    ),
    Command(
        "evaluate",
        cmd_evaluate,
        "evaluate an agent and the baselines on the same start poses",
        (arg("--agent", required=True, help="agent1 .. agent5, or e.g. agent4-deployable"), *RUN),
    ),
    Command(
        "report",
        cmd_report,
        "write report.md and report.html of a run",
        (
            arg(
                "--seeds",
                nargs="*",
                default=[],
                metavar="RUN",
                help="run folders of the same study with other seeds: adds confidence "
                "intervals over seeds",
            ),
            *RUN,
        ),
    ),
    Command(
        "results",
        cmd_results,
        "write a results document (docs/RESULTS.md) from run folders or their digests: one "
        "section per study",
        (
            arg(
                "--runs",
                nargs="+",
                required=True,
                metavar="RUN",
                help="run folders, or their digests (the .json files it writes into "
                "results/digests/ beside --out: what it read of each run folder); those that "
                "differ only in their seed are one study",
            ),
            arg("--out", required=True, help="the Markdown file to write"),
        ),
    ),
    Command(
        "bench",
        cmd_bench,
        "benchmark every part of a step; targets as measured ratios (JSON)",
        (
            arg("--json", default=None, help="write the full results to this file"),
            arg(
                "--quick",
                action="store_true",
                help="few repeats: checks the harness, not a measurement",
            ),
            arg(
                "--endurance",
                type=int,
                default=0,
                metavar="STEPS",
                help="also run STEPS env steps in one process: memory growth, leaked PyBullet "
                "clients",
            ),
            CONFIG,
            arg(
                "--run",
                default=None,
                help="a run with a trained M(S_objects): real classifier + agreement check",
            ),
        ),
    ),
    Command(
        "reproduce",
        cmd_reproduce,
        "the whole study, resumable: image sets, classifiers, agents, evaluation, report",
        (
            ConfigArgs(
                help="tiny | quick | standard | paper | a YAML file (default: quick, or the "
                "run's own config when --run has one); --preset is the same flag",
                aliases=("--preset",),
            ),
            arg("--run", default=None, help="run folder (default: runs/<config>)"),
            arg(
                "--jobs",
                type=_positive_int,
                default=0,
                help="stages run at once, each in its own process, when they do not depend on "
                "each other (default: one per CPU core / classifier.threads); the results do "
                "not depend on it",
            ),
            arg(
                "--reuse",
                type=Path,
                default=None,
                metavar="RUN",
                help="take the image sets and classifiers of this run folder when it made them "
                "with the same seed, scene, dataset and classifier settings (then not made again: "
                "a study that changes only the env, the agents or the evaluation; their seconds "
                "and provenance go with them); the folder is only read",
            ),
        ),
    ),
    Command(
        "sweep",
        cmd_sweep,
        "the study for several seeds, one run folder per seed, and the across-seed report",
        (
            ConfigArgs(help="tiny | quick | standard | paper | a YAML file (default: quick)"),
            arg("--seeds", nargs="+", type=int, required=True, help="e.g. --seeds 0 1 2"),
            arg("--runs", required=True, help="folder of the seeds' run folders (DIR/seed-K)"),
            arg(
                "--reuse",
                type=Path,
                default=None,
                metavar="DIR",
                help="another sweep's --runs folder: each seed takes DIR/seed-K's image sets and "
                "classifiers as `nbv reproduce --reuse` does (a seed DIR lacks is made from the "
                "start); every source is checked before any work",
            ),
            arg(
                "--local-sequential",
                action="store_true",
                help="the seeds one after another on this machine, without Ray (the same run "
                "folders and report)",
            ),
            arg(
                "--address",
                default=None,
                help="the Ray cluster to run on (auto | HOST:PORT | ray://HOST:PORT); default: "
                "a local Ray sized to this machine",
            ),
            arg(
                "--jobs",
                type=_positive_int,
                default=0,
                help="with --local-sequential: stages run at once within a seed (as reproduce "
                "--jobs)",
            ),
        ),
    ),
)


def build_parser() -> argparse.ArgumentParser:
    """``nbv``'s parser, made from :data:`GROUPS` and :data:`COMMANDS`."""
    parser = _Parser(prog="nbv", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for command in COMMANDS:
        words = command.name.split()
        if len(words) == 1:
            parent = sub
        else:
            if words[0] not in groups:
                g = sub.add_parser(words[0], help=GROUPS[words[0]])
                groups[words[0]] = g.add_subparsers(
                    dest="subcommand", metavar="SUBCOMMAND", required=True
                )
            parent = groups[words[0]]
        p = parent.add_parser(words[-1], help=command.help, description=command.help)
        p.set_defaults(handler=command.handler)
        for a in command.args:
            if isinstance(a, ConfigArgs):
                a.add_to(p)
            else:
                p.add_argument(*a.names, **a.kwargs)
    return parser


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from nbv import __version__

        print(__version__)
        return 0
    if not hasattr(args, "handler"):
        parser.print_help()
        return 2
    with contextlib.suppress(ValueError):  # only the main thread may set handlers
        signal.signal(signal.SIGTERM, _terminated)  # `kill` is treated like Ctrl-C: resumable
    try:
        return int(args.handler(args) or 0)
    except OSError as exc:  # a full disk, a read-only folder, a path through a file, ...
        from nbv.io import StorageError

        where = f"{exc.filename}: " if exc.filename else ""
        advice = (
            " (nothing torn was left: free space or make the folder writable, then run the "
            "same command again; it resumes)"
            if isinstance(exc, StorageError)
            else ""
        )
        print(f"nbv: error: {where}{exc.strerror or exc}{advice}", file=sys.stderr)
        return 2
    except NbvError as exc:
        new_run = getattr(args, "new_run", None)
        if new_run is not None:  # failed before any work: leave no config.yaml behind
            from nbv.run import discard_if_untouched

            discard_if_untouched(*new_run)
        print(f"nbv: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nbv: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        if getattr(args, "lock", None) is not None:
            args.lock.release()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
