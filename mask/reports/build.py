"""``make figures``: query MLflow once per declared experiment, then write every figure, table and claim."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from mask import currency, experiments, profiles, robustness, schema, tomlfile
from mask.paths import BadNameError, check_name
from mask.reports import (
    ablation,
    catalog,
    claims,
    diagnosis,
    fidelity,
    figures,
    generic,
    k_ablation,
    ladder,
    tables,
)
from mask.reports import robustness as robustness_report
from mask.reports.aggregate import ExperimentResult, Series, group
from mask.reports.catalog import ExperimentSpec
from mask.reports.queries import (
    count_runs,
    fetch_runs,
    load_trace,
    numerics_line,
    profiles_found,
    resolve_tracking_uri,
    store_missing,
)
from mask.traces import TRACE_ARTIFACT, Trace

HOW_TO_MAKE_RUNS = (
    "Make them with `make reproduce PROFILE=quick` (short budget, minutes) or "
    "`make reproduce` (the paper's budget), then run `make figures` again."
)


def user_experiments(files=None) -> list:
    """The declared experiments that get the generic figures (``generic.py``): ``files`` if given, else every
    experiment file in ``studies/`` that is not one of the paper's three."""
    paper = {s.name for s in catalog.paper().experiments}
    paths = (
        [f for f in files if not robustness.is_robustness(f)]
        if files
        else [
            tomlfile.studies_dir() / f for f, name, _ in experiments.list_experiments() if name not in paper
        ]
    )
    return [experiments.load_experiment(p) for p in paths]


def robustness_experiments(files=None) -> list:
    """The declared robustness experiments (``mask/robustness.py``): those among ``files`` if given, else every
    robustness file in ``studies/``."""
    paths = [f for f in files if robustness.is_robustness(f)] if files else robustness.declared()
    return [robustness.load(p) for p in paths]


def build_all(
    out_dir: str | Path = "reports",
    profile: str | None = None,
    tracking_uri: str | None = None,
    echo: Callable[[str], None] = print,
    files=None,
) -> int:
    """Build all figures, tables and the claims check into ``out_dir/<profile>/``; returns the exit code.

    ``profile``: the profile tag to report on ("quick", "paper", or any other); ``None`` builds every
    profile that has runs (the declared ones first, in the order of ``studies/profiles.toml``, then every other
    profile tag, e.g. ``custom``), each in its own
    folder, so a quick look never overwrites the paper-budget results. With no runs it says how to make them and returns 0.
    """
    uri = resolve_tracking_uri(tracking_uri)
    paper = catalog.paper().experiments
    names = ", ".join(s.name for s in paper)
    if store_missing(uri):
        echo(f"No MLflow store at {uri}: no runs of the declared experiments ({names}). {HOW_TO_MAKE_RUNS}")
        return 0
    try:
        users = user_experiments(files)
        robs = robustness_experiments(files)
    except experiments.ExperimentError as err:
        echo(f"error: {err}")
        return 2
    user_specs = tuple(ExperimentSpec(e.name, e.env, generic.metrics_of(e), ()) for e in users)
    rob_specs = tuple(ExperimentSpec(r.name, r.env, tuple(r.metrics), ()) for r in robs)
    try:
        client = MlflowClient(uri)
        everything = (paper if not files else ()) + user_specs + rob_specs
        if profile:
            wanted = (profile,)
        else:  # the declared profiles first, then every other profile the runs carry (custom, a user's own)
            found = profiles_found(client, everything)
            declared = profiles.names()
            wanted = declared + tuple(sorted(found - set(declared)))
        counts = {}
        for p in wanted:
            try:
                check_name(p, f"profile tag {schema.TAG_PROFILE}", "reports/")  # it becomes out_dir/<p>/
            except BadNameError as err:
                echo(f"  skipped runs of budget {p!r}: {err}")
                continue
            counts[p] = (
                count_runs(client, paper if not files else (), p)
                + count_runs(client, user_specs, p)
                + count_runs(client, rob_specs, p)
            )
    except MlflowException as err:
        echo(f"Cannot read the MLflow store at {uri}: {err}")
        return 1
    chosen = [p for p, n in counts.items() if n]
    if not chosen:
        wanted = " or ".join(counts)
        echo(
            f"No runs of the declared experiments ({names}) for profile {wanted} in {uri}. {HOW_TO_MAKE_RUNS}"
        )
        return 0
    for p in chosen:
        if not files:
            build_profile(client, p, Path(out_dir) / p, echo)
        for exp in users:
            written = generic.build(client, exp, p, Path(out_dir) / p)
            if written:
                echo(f"  {exp.name}: wrote {len(written)} files to {Path(out_dir) / p / exp.name}/")
        for rob in robs:
            written = robustness_report.build(client, rob, p, Path(out_dir) / p)
            if written:
                echo(f"  {rob.name}: wrote {len(written)} files to {Path(out_dir) / p / rob.name}/")
    return 0


def build_profile(client: MlflowClient, profile: str, out: Path, echo: Callable[[str], None]) -> list[Path]:
    """Every figure, table and the claims check of one profile, into ``out``; returns the files written."""
    p = catalog.paper()
    ignored: dict[str, list] = {spec.name: [] for spec in p.experiments}
    results = {
        spec.name: group(spec, profile, fetch_runs(client, spec, profile, ignored[spec.name]))
        for spec in p.experiments
    }
    out.mkdir(parents=True, exist_ok=True)
    notes = data_notes(results) + version_notes(ignored)
    reported = [run for r in results.values() for s in r.series for run in s.runs]
    fig2, fig3, fig4 = results[p.fig2.name], results[p.fig3.name], results[p.fig4.name]
    raster_trace, raster_note = _trace(client, fig2.get(p.mask_k4), notes)
    macf = [_trace(client, fig3.get(s), notes) for s in (p.mask_k1, p.qmix)]
    k_effect = k_ablation.collect(client, fig4, notes)
    written = [
        *figures.fig2(fig2, out),
        *figures.fig3(fig3, out),
        *figures.fig4(fig4, k_effect, out),
        *k_ablation.write(k_effect, fig4, out),
        *figures.erasure(fig2, out),
        *figures.schedule_raster(raster_trace, raster_note, profile, out),
        *figures.macf_trajectories(macf, profile, out),
        *tables.write(results, out),
        *claims.write(claims.evaluate_all(results, profile), profile, notes, out, numerics_line(reported)),
        *fidelity.write(client, profile, out),
        *ablation.write(client, profile, out),
        *ladder.write(client, profile, out),
        *diagnosis.write(client, profile, out),
    ]
    echo(
        f"Reports for profile {profile}"
        + "".join(
            f"\n  {name}: {r.seed_counts()} in {sum(1 for s in r.series if s.n_seeds)}/{len(r.series)} series"
            for name, r in results.items()
        )
    )
    for note in notes:
        echo(f"  note: {note}")
    echo(f"  wrote {len(written)} files to {out}/")
    return written


def data_notes(results: dict[str, ExperimentResult]) -> list[str]:
    """Everything a reader must know about the data: missing series, failed, unfinished and extra runs."""
    notes = []
    for name, r in results.items():
        if r.missing:
            notes.append(f"{name}: missing series (drawn as absent): {', '.join(s.label for s in r.missing)}")
        for run in r.failed:
            notes.append(f"{name}: FAILED run excluded from statistics: {run.describe()}")
        for run in r.unfinished:
            notes.append(f"{name}: run not finished, included as it stands: {run.describe()}")
        for s in r.extra:
            notes.append(f"{name}: runs outside the declared series, drawn and tabulated as '{s.label}'")
    return notes


def version_notes(ignored: dict[str, list]) -> list[str]:
    """One note per experiment that has runs of another results version than the code gives their configs, and
    one per experiment that has runs of the current version whose run key its file does not declare (a series
    at an old default, or at a budget the profile does not give yet), each left out of every statistic."""
    notes = []
    for name, runs in ignored.items():
        old, superseded_runs = [], []
        for r in runs:
            (superseded_runs if currency.is_current(r.tags, r.params) else old).append(r)
        if old:
            made = sorted({r.tags.get(schema.TAG_RESULTS_VERSION, "none") for r in old})
            now = sorted({currency.current_version(r.tags, r.params) for r in old})
            notes.append(
                f"{name}: {len(old)} run(s) of another results version ({', '.join(made)}; "
                f"current {', '.join(now)}) left out"
            )
        superseded = sorted({r.tags.get(schema.TAG_SERIES, "?") for r in superseded_runs})
        if superseded:
            notes.append(
                f"{name}: {len(superseded_runs)} run(s) whose run key the experiment file does not declare under "
                f"this profile (made at another setting of the series, an old default or another budget: "
                f"{', '.join(superseded)}) left out"
            )
    return notes


def _trace(client: MlflowClient, series: Series, notes: list[str]) -> tuple[Trace | None, str]:
    """The episode trace of the series' lowest-seed run that has one, and a note saying what it is."""
    if not series.runs:
        return None, f"no runs of {series.label}"
    for run in series.runs:
        trace = load_trace(client, run, notes)
        if trace is None:
            continue
        when = f", after {trace.t_env:,} steps" if trace.t_env is not None else ""
        return trace, f"{series.label}, seed {run.seed}{when}"
    return None, f"no run of {series.label} logged {TRACE_ARTIFACT}"
