"""The `mask` command: train one run, reproduce the paper, run a study, build figures, browse runs, and
export / import finished runs as small text files that travel in git.

Every subcommand validates its input before anything runs: a bad key, value, algorithm or file is an error
that names the problem and exits non-zero, and never touches what is already recorded.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mask import __version__, mlflow_ui, paths, registry, schema, store, tracking, transfer
from mask.signals import Terminated, signal_handlers

# Modules that load torch, PettingZoo (mask.envs, mask.config), Optuna or matplotlib are imported by the
# commands that use them.

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1


def _train_help(algo: str | None = None, env: str | None = None) -> str:
    """The epilog of `mask train --help`: every config key with its default and meaning; with ``--algo`` (and
    ``--env``) also the value that algorithm runs at where its declaration changes the default; every
    environment's parameters with their defaults; the registered algorithms."""
    from mask import config, envs
    from mask.config import RunConfig, field_docs

    docs, defaults = field_docs(), RunConfig()
    chosen = None
    if algo in registry.names():
        try:
            chosen = config.resolve({"algo": algo, **({"env": env} if env else {})})
        except config.ConfigError:
            chosen = None
    head = "every config key (set with --set key=value; environment parameters with --set env.<name>=value)"
    if chosen is not None:
        head += (
            f"; '{algo}' column: the value {algo} runs at"
            + (f" on {env}" if env else "")
            + ", where it differs"
        )
    lines = [head + ":", ""]
    for name, doc in docs.items():
        generic = getattr(defaults, name)
        mine = getattr(chosen, name) if chosen is not None else generic
        if chosen is None:
            lines.append(f"  {name:<24} default {generic!r:<14} {doc}".rstrip())
            continue
        column = f"{algo}: {mine!r}" if mine != generic and name not in ("algo", "env") else ""
        lines.append(f"  {name:<24} default {generic!r:<14} {column:<24} {doc}".rstrip())
    lines += ["", "environment parameters (--set env.<name>=value; `mask eval --set` takes them too):"]
    for name in [env] if env in envs.names() else envs.names():
        lines.append(f"  {name}:")
        meaning = envs.param_docs(name)
        for key, value in envs.spec(name).params.items():
            lines.append(f"    env.{key:<20} default {value!r:<18} {meaning.get(key, '')}".rstrip())
    lines += [
        "",
        "algorithms (their declarations override the defaults above; --algo NAME --help shows them):",
    ]
    for name in registry.names():
        spec = registry.get(name)
        lines.append(
            f"  {name:<10} channel={spec.channel} encoder={spec.encoder} head={spec.head} "
            f"mixer={spec.mixer} risk={spec.risk}({spec.risk_param:g})"
        )
    return "\n".join(lines)


def _flag_value(argv: list[str], flag: str) -> str | None:
    """The value given to ``flag`` in ``argv`` (``--flag V`` or ``--flag=V``), before argparse has run."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def _progress_printer(prefix: str = ""):
    state = {"last": 0.0}

    def show(p) -> None:
        now = time.monotonic()
        if now - state["last"] < 5.0:
            return
        state["last"] = now
        eta = (p.t_max - p.t_env) / p.steps_per_s if p.steps_per_s > 0 else float("inf")
        test = " ".join(
            f"{k.split('/')[-1]}={v:.3g}"
            for k, v in p.last_test.items()
            if k.endswith(("win_group_mean", "return_mean", "crashes_mean", "comm_rate"))
        )
        print(
            f"{prefix}t_env {p.t_env}/{p.t_max} ({100 * p.t_env / p.t_max:.0f}%)  {p.steps_per_s:.0f} steps/s  "
            f"ETA {eta:.0f}s  episodes {p.episodes}  updates {p.updates}  {test}",
            flush=True,
        )

    return show


def cmd_train(args: argparse.Namespace) -> int:
    from mask import config, profiles
    from mask.checkpoint import CheckpointError
    from mask.tracked_run import train

    overrides = config.parse_set(args.set or [])
    for key, value in (
        ("algo", args.algo),
        ("env", args.env),
        ("k", args.k),
        ("seed", args.seed),
        ("erasure_p", args.erasure),
        ("t_max", args.t_max),
        ("torch_threads", args.threads),
    ):
        if value is not None:
            overrides[key] = value
    if args.profile:
        overrides["profile"] = args.profile
    experiment = paths.check_name(schema.DEFAULT_EXPERIMENT if args.experiment is None else args.experiment)
    cfg = config.resolve(overrides)
    if args.profile and profiles.get(args.profile).for_env(cfg.env) is None:
        raise config.ConfigError(
            f"profile '{args.profile}' declares no budget for {cfg.env} (studies/profiles.toml: "
            f"{', '.join(sorted(profiles.get(args.profile).per_env))} only)"
        )
    key = config.run_key(cfg)
    print(
        f"run {key}: {cfg.algo} on {cfg.env} (K={cfg.k_effective}, seed {cfg.seed}, t_max {cfg.t_max}, "
        f"profile {cfg.profile}) -> MLflow experiment '{experiment}'",
        flush=True,
    )
    try:
        with signal_handlers():
            result = train(
                cfg,
                experiment=experiment,
                progress=_progress_printer(),
                retry_failed=args.retry_failed,
                from_checkpoint=args.from_checkpoint,
            )
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Terminated as exc:
        run = tracking.find_run(tracking.get_or_create_experiment(experiment), key)
        what = f"run {run.info.run_id} marked {run.info.status}" if run is not None else "no run recorded"
        print(
            f"stopped by {exc.name}: {what} ({run.data.tags.get(schema.TAG_FAILURE, '') if run else ''}); "
            "the same command resumes it",
            file=sys.stderr,
        )
        return exc.exit_code
    summary = " ".join(f"{k}={v:.4g}" for k, v in sorted(result.metrics.items()) if k.endswith("_mean"))
    print(f"{result.status}: run {result.run_id} ({result.reason or 'ok'}) {summary}")
    return 0 if result.status in ("FINISHED", "SKIPPED", "HELD") else EXIT_FAILED


def _selection(args: argparse.Namespace):
    """The runs that ``--series`` / ``--seeds`` select (``sweep.Selection``); ``ValueError`` for a bad seed list."""
    from mask import sweep

    seeds: tuple[int, ...] = ()
    if args.seeds:
        try:
            seeds = tuple(int(x) for x in args.seeds.split(",") if x.strip())
        except ValueError:
            raise ValueError(
                f"--seeds {args.seeds!r}: a comma-separated list of integers, e.g. --seeds 2,3"
            ) from None
        if not seeds:
            raise ValueError(f"--seeds {args.seeds!r}: no seed in it")
    return sweep.Selection(series=tuple(args.series or ()), seeds=seeds)


def cmd_reproduce(args: argparse.Namespace) -> int:
    try:
        selection = _selection(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.plan:
        from mask import planning

        return planning.describe(
            args.files or None, args.profile, num_cpus=args.num_cpus, selection=selection
        )
    from mask import sweep

    return sweep.reproduce(
        args.profile,
        address=args.address,
        max_retries=args.max_retries,
        files=args.files or None,
        num_cpus=args.num_cpus,
        retry_failed=args.retry_failed,
        selection=selection,
    )


def cmd_study(args: argparse.Namespace) -> int:
    from mask import study

    return study.run_study(
        args.file,
        address=args.address,
        n_trials=args.n_trials,
        num_cpus=args.num_cpus,
        profile=args.profile,
        max_retries=args.max_retries,
    )


def cmd_study_export(args: argparse.Namespace) -> int:
    from mask import study_transfer

    return study_transfer.run_export(args.file, profile=args.profile, out_dir=args.out)


def cmd_study_import(args: argparse.Namespace) -> int:
    from mask import study_transfer

    return study_transfer.run_import(args.file, profile=args.profile, source=args.source)


def cmd_figures(args: argparse.Namespace) -> int:
    from mask.reports.build import build_all

    store.check_store()  # a bad URI or a corrupt database: one line, exit 2, nothing touched
    return build_all(
        out_dir=args.out or str(paths.project_home() / "reports"),
        profile=args.profile,
        files=args.files or None,
    )


def cmd_study_ui(args: argparse.Namespace) -> int:
    from mask import study

    return study.dashboard(host=args.host, port=args.port, storage=args.storage)


def cmd_eval(args: argparse.Namespace) -> int:
    from mask import config
    from mask.evaluate import EvalError, evaluate

    try:
        res = evaluate(
            args.run,
            episodes=args.episodes,
            seed=args.seed,
            erasure=args.erasure,
            env_overrides=config.parse_set(args.set or []),
            render=args.render,
            log=not args.no_log,
            out_dir=args.out,
        )
    except (EvalError, config.ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = res["config"]
    print(
        f"{cfg.algo} on {cfg.env} (K={cfg.k_effective}, erasure p={cfg.erasure_p:g}), "
        f"{cfg.test_episodes} greedy episodes:"
    )
    for k, v in sorted(res["metrics"].items()):
        print(f"  {k:<28} {v:.4g}")
    if res["artifact"]:
        print(f"  rendered episode: {res['artifact']}")
    if res["run_id"]:
        print(f"  logged as evaluation run {res['run_id']}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    uri = store.tracking_uri()
    db = store.sqlite_path(uri)
    if db is not None and not db.exists():
        print(f"No MLflow store at {uri}: nothing to export.")
        return 0
    try:
        result = transfer.export_runs(args.out, profile=args.profile)
    except transfer.TransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    folders = sorted({str(f.parent) for f in result.files})
    weights = (
        f"; {result.weights} with their policy ({result.weight_bytes / 1024:.0f} KiB in all)"
        if result.weights
        else ""
    )
    print(
        f"exported {len(result.files)} finished run(s) ({len(result.written)} written, "
        f"{len(result.unchanged)} unchanged{weights}) to {', '.join(folders) or 'nowhere (no finished runs)'}"
    )
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    try:
        result = transfer.import_runs(args.paths)
    except transfer.TransferError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for line in result.conflicts:
        print(f"warning: {line}", file=sys.stderr)
    print(
        f"imported {len(result.imported)} run(s); {len(result.present)} already present"
        + (f"; {len(result.conflicts)} not imported (see warnings)" if result.conflicts else "")
        + (f"; weights added to {result.weights_added} present run(s)" if result.weights_added else "")
    )
    if result.without_weights:
        print(
            f"note: {len(result.without_weights)} imported training run(s) carry no weights (exported before "
            "policies travelled with their runs): `mask eval` and robustness evaluations need them trained"
        )
    return 0


def cmd_ui(args: argparse.Namespace) -> int:
    return mlflow_ui.ui(host=args.host, port=args.port, workers=args.workers)


def cmd_algorithms(args: argparse.Namespace) -> int:
    for name in registry.names():
        spec = registry.get(name)
        print(f"{name}: {spec.source}")
        for d in spec.deviations:
            print(f"    deviation: {d}")
    return 0


_RETRY_HELP = (
    "train runs that FAILED by diverging again (resumed from their last checkpoint into the same MLflow "
    "run) instead of reporting them as failed; finished runs are still skipped"
)


def _add_max_retries(p: argparse.ArgumentParser) -> None:
    from mask.sweep import DEFAULT_MAX_RETRIES

    p.add_argument(
        "--max-retries",
        type=int,
        default=DEFAULT_MAX_RETRIES,
        dest="max_retries",
        help=f"retries of a run whose worker died (default {DEFAULT_MAX_RETRIES})",
    )


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (argparse names the option and exits 2 otherwise)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; ``argv`` (default: the command line) only chooses what `mask train --help` shows
    (``--algo`` / ``--env``)."""
    from mask import envs, profiles
    from mask.checkpoint import RESUME_CHOICES

    argv = sys.argv[1:] if argv is None else argv
    description = " ".join(__doc__.split("\n\n", 1)[0].split())  # the whole first paragraph
    parser = argparse.ArgumentParser(prog="mask", description=description)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__} (mask-repro)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "train",
        help="train one run",
        epilog=_train_help(_flag_value(argv, "--algo"), _flag_value(argv, "--env")),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algo", help=f"registered algorithm ({', '.join(registry.names())})")
    p.add_argument("--env", help=f"environment ({', '.join(envs.names())})")
    p.add_argument("--k", type=int, help="channel access constraint K (0..N)")
    p.add_argument(
        "--seed",
        type=int,
        help="seeds the environment, the networks, exploration and the channel noise (default 1)",
    )
    p.add_argument("--erasure", type=float, help="probability that a score reaches the arbiter (default 1)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--profile",
        choices=profiles.names(),
        help="a profile of studies/profiles.toml (quick = a pipeline check, paper = the paper's protocol)",
    )
    g.add_argument("--t-max", type=int, dest="t_max", help="environment steps of training")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config key (repeatable)")
    p.add_argument("--experiment", help="MLflow experiment name (default 'adhoc'; letters, digits, _ - .)")
    p.add_argument("--retry-failed", "--force", action="store_true", dest="retry_failed", help=_RETRY_HELP)
    p.add_argument("--threads", type=int, help="torch threads (default 1)")
    p.add_argument(
        "--from-checkpoint",
        choices=RESUME_CHOICES,
        default="latest",
        dest="from_checkpoint",
        help="what an unfinished run resumes from: its newest checkpoint that passes its checksum (default), "
        "the previous one, or none (a fresh start into the same MLflow run)",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("reproduce", help="run every declared paper experiment through Ray")
    p.add_argument(
        "--profile",
        default="paper",
        help="a profile the experiment files declare: quick, short, paper, or your own (default paper)",
    )
    p.add_argument("--address", help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    _add_max_retries(p)
    p.add_argument("--num-cpus", type=int, dest="num_cpus", help="CPUs of the local Ray (default: all)")
    p.add_argument("--retry-failed", "--force", action="store_true", dest="retry_failed", help=_RETRY_HELP)
    p.add_argument(
        "--plan",
        action="store_true",
        help="print what would be skipped, copied and trained (per series, with the env steps left) and the "
        "wall-time estimate on --num-cpus CPUs (default: this machine's), and the evaluations to make; trains, "
        "copies and writes nothing",
    )
    p.add_argument(
        "--series",
        action="append",
        metavar="LABEL",
        help="train only this series, by its label as --plan prints it (e.g. 'MASK (K=2)'); repeat for several, "
        "in the order they should train. "
        "With --seeds, a part of the runs with the files' own run keys, to split them between machines",
    )
    p.add_argument("--seeds", help="train only these seeds of the selected series, e.g. 2,3")
    p.add_argument(
        "files",
        nargs="*",
        help="experiment or robustness files (default: the paper experiments, then their robustness evaluations)",
    )
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("study", help="an Optuna study declared in a TOML file")
    p.add_argument("file")
    p.add_argument("--address", help="Ray cluster address")
    p.add_argument(
        "--n-trials",
        type=int,
        dest="n_trials",
        help="the number of trials to reach in all (finished and imported ones count), instead of the study file's n_trials: e.g. a few per machine allocation",
    )
    _add_max_retries(p)
    p.add_argument(
        "--profile",
        default="default",
        help="default (the file's budget) or a declared [profiles.<name>], e.g. quick",
    )
    p.add_argument("--num-cpus", type=int, dest="num_cpus", help="CPUs of the local Ray (default: all)")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "study-export",
        help="write a study's trials and their MLflow runs to reports/studies/<study>/ (study.json, runs/), "
        "to continue it on another machine with study-import",
    )
    p.add_argument("file", help="the study file, e.g. studies/study_lambda_repr.toml")
    p.add_argument("--profile", default="default", help="default or a declared [profiles.<name>]")
    p.add_argument(
        "--out",
        help="folder that gets studies/<study>/ (default: $MASK_HOME/reports, MASK_HOME = the working "
        "directory unless set)",
    )
    p.set_defaults(func=cmd_study_export)

    p = sub.add_parser(
        "study-import",
        help="load an exported study into this machine's Optuna storage and MLflow store (idempotent); "
        "`mask study FILE` then continues it without rerunning a finished trial",
    )
    p.add_argument("file", help="the study file the export was made from")
    p.add_argument("--profile", default="default", help="default or a declared [profiles.<name>]")
    p.add_argument(
        "--from",
        dest="source",
        metavar="PATH",
        help="the exported study.json or its folder (default: $MASK_HOME/reports/studies/<study>/)",
    )
    p.set_defaults(func=cmd_study_import)

    p = sub.add_parser("study-ui", help="optuna-dashboard over the study storage, on 127.0.0.1")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--storage", help="an Optuna storage URL (default: $MASK_OPTUNA_STORAGE or runs/optuna)")
    p.set_defaults(func=cmd_study_ui)

    p = sub.add_parser("figures", help="rebuild the paper's figures, tables and claims check from MLflow")
    p.add_argument(
        "--out",
        help="output folder (default: $MASK_HOME/reports, MASK_HOME = the working directory unless set)",
    )
    p.add_argument("--profile", help="quick, short, paper or your own (default: every profile that has runs)")
    p.add_argument(
        "files",
        nargs="*",
        help="experiment files: only their generic figures and tables "
        "(default: the paper's figures and every declared experiment)",
    )
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser(
        "eval", help="evaluate a trained policy greedily (other channel or env settings), render an episode"
    )
    p.add_argument(
        "run",
        metavar="RUN",
        help="an MLflow run id, a run key, or a model.pt / checkpoint.pt / *.policy.pt.xz path",
    )
    p.add_argument("--episodes", type=int, help="greedy episodes (default: the paper's test protocol)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default 0)")
    p.add_argument("--erasure", type=float, help="probability that a score reaches the arbiter")
    p.add_argument(
        "--set", action="append", metavar="env.KEY=VALUE", help="an environment parameter (repeatable)"
    )
    p.add_argument("--render", default="none", choices=("none", "ansi", "gif"), help="render one episode")
    p.add_argument(
        "--out",
        type=Path,
        help="folder for the rendered episode (default: kept as the evaluation run's artifact only; with "
        "--no-log, $MASK_HOME/renders)",
    )
    p.add_argument("--no-log", action="store_true", dest="no_log", help="do not log an evaluation run")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "export",
        help="write every finished run of the declared experiments and of `mask train` (adhoc) to "
        "reports/<profile>/runs/*.json, each with its policy when the store has its weights",
    )
    p.add_argument("--profile", help="only runs of this budget tag (default: every profile)")
    p.add_argument(
        "--out",
        help="folder that gets <profile>/runs/ (default: $MASK_HOME/reports, MASK_HOME = the working "
        "directory unless set)",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("import", help="load exported run files (or folders of them) into the MLflow store")
    p.add_argument("paths", nargs="+", metavar="PATH", help="run files or folders, e.g. reports/paper/runs")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("ui", help="the MLflow UI over the project's store, on 127.0.0.1")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=mlflow_ui.DEFAULT_WORKERS,
        help=f"server processes (default {mlflow_ui.DEFAULT_WORKERS}: one user's store; MLflow's own default is 4)",
    )
    p.set_defaults(func=cmd_ui)

    p = sub.add_parser("algorithms", help="list registered algorithms with their sources and deviations")
    p.set_defaults(func=cmd_algorithms)
    return parser


def main(argv: list[str] | None = None) -> int:
    from mask.config import ConfigError

    args = build_parser(argv).parse_args(argv)
    try:
        return args.func(args)
    except (
        ConfigError,
        paths.BadNameError,
        store.TrackingError,
    ) as exc:  # one line naming the problem, nothing changed
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:  # Ctrl-C outside a training loop: nothing half-done to report
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        damaged = store.store_error(exc)  # a damaged store met by a query: one line, not a traceback or SQL
        if damaged is None:
            raise
        print(f"error: {damaged}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
