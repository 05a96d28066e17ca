"""The tables: per series, final and averaged-over-training metrics over seeds, in Markdown and LaTeX.

Every cell is ``mean ± std [95% t interval]`` over seeds (definitions in ``mask.reports.aggregate``).
The same numbers go, unrounded, to ``summary.csv``.
"""

from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass
from pathlib import Path

from mask import schema
from mask.reports import catalog
from mask.reports.aggregate import (
    FINAL_FRACTION,
    INTERVAL_METHOD,
    LATE_FRACTION,
    Estimate,
    ExperimentResult,
    Series,
    estimate,
)
from mask.reports.catalog import SeriesSpec
from mask.reports.queries import numerics_counts


@dataclass(frozen=True)
class Column:
    header: str
    metric: str
    summary: str


@dataclass(frozen=True)
class TableSpec:
    name: str
    title: str
    experiment: str
    columns: tuple[Column, ...]
    only: tuple[SeriesSpec, ...] = ()  # a subset of the experiment's series (all when empty)


WIN_FINAL = Column("final group-win", schema.M_TEST_WIN_GROUP, "final")
WIN_AVERAGE = Column("group-win averaged over training", schema.M_TEST_WIN_GROUP, "average")
COMM_FINAL = Column("final comm. rate (post-erasure)", schema.M_TEST_COMM_RATE, "final")
SCHED_FINAL = Column("final scheduled rate", schema.M_TEST_SCHEDULED_RATE, "final")


@functools.cache
def table_specs() -> tuple[TableSpec, ...]:
    """The tables of the paper's figures (``catalog.paper()``, read on first use)."""
    p = catalog.paper()
    return (
        TableSpec(
            "fig2", "Hallway Group (Figure 2)", p.fig2.name, (WIN_FINAL, WIN_AVERAGE, COMM_FINAL, SCHED_FINAL)
        ),
        TableSpec(
            "fig3",
            "MACF (Figure 3)",
            p.fig3.name,
            (
                Column("final return", schema.M_TEST_RETURN, "final"),
                Column("return averaged over training", schema.M_TEST_RETURN, "average"),
                Column("late-training return std", schema.M_TEST_RETURN, "late_std"),
                Column("final crashes / episode", schema.M_TEST_CRASHES, "final"),
                Column("crashes / episode averaged over training", schema.M_TEST_CRASHES, "average"),
            ),
        ),
        TableSpec("fig4", "Hallway Group, effect of K (Figure 4)", p.fig4.name, (WIN_AVERAGE, WIN_FINAL)),
        TableSpec(
            "erasure",
            "Erasure channel, p = 0.7 (Hallway Group, from Figure 2's runs)",
            p.fig2.name,
            (WIN_FINAL, COMM_FINAL, SCHED_FINAL),
            only=(p.mask_k4, p.mask_k4_erasure),
        ),
    )


DEFINITIONS = (
    f"Cells: mean ± std (ddof = 1) over seeds [95% interval of the mean: {INTERVAL_METHOD}, "
    "mean ± t(0.975, n - 1) * std / sqrt(n)]. Final = mean of a seed's test "
    f"evaluations in the last {FINAL_FRACTION:.0%} of its steps; averaged over training = mean of all its test "
    f"evaluations; late-training std = std of its test curve over the last {LATE_FRACTION:.0%} of its steps. "
    "Env steps = training environment steps of the longest seed. FAILED runs are excluded. Numerics: the float "
    "order of the runs' code (tag mask.numerics, mask/versions.py; none: made before it was recorded), which a "
    "table may mix."
)


@dataclass(frozen=True)
class Row:
    series: Series
    steps: int | None
    cells: tuple[Estimate, ...]


def rows(table: TableSpec, result: ExperimentResult) -> list[Row]:
    chosen = [result.get(s) for s in table.only] if table.only else result.series
    out = []
    for series in chosen:
        cells = tuple(estimate([series.per_seed(c.metric, c.summary)]) for c in table.columns)
        out.append(Row(series, series.max_step(table.columns[0].metric), cells))
    return out


def decimals(*xs: float) -> int:
    """Decimals that give the largest of ``xs`` three significant figures (at most 3, never scientific)."""
    largest = max((abs(x) for x in xs if not math.isnan(x)), default=0.0)
    return 2 if largest == 0 else min(3, max(0, 2 - math.floor(math.log10(largest))))


def number(x: float, digits: int | None = None) -> str:
    if math.isnan(x):
        return "n/a"
    return f"{x:.{decimals(x) if digits is None else digits}f}"


def cell_text(e: Estimate) -> str:
    """'mean ± std [lo, hi]', all with the precision of the largest of mean and interval."""
    if math.isnan(e.value):
        return "-"
    digits = decimals(e.value, e.lo, e.hi)
    text = number(e.value, digits)
    if not math.isnan(e.std):
        text += f" ± {number(e.std, digits)}"
    if not math.isnan(e.lo):
        text += f" [{number(e.lo, digits)}, {number(e.hi, digits)}]"
    return text


def _seeds_text(series: Series) -> str:
    return f"{series.n_seeds}" + (f" (+{len(series.failed)} failed)" if series.failed else "")


def _caption(table: TableSpec, result: ExperimentResult, table_rows: list[Row]) -> str:
    numerics = numerics_counts(run for row in table_rows for run in row.series.runs)
    return f"{table.title}. Budget: profile {result.profile}, {result.seed_counts()}. Numerics: {numerics}."


def _headers(table: TableSpec) -> list[str]:
    return ["series", "seeds", "env steps", *(c.header for c in table.columns)]


def _cells(row: Row) -> list[str]:
    label = row.series.label + ("" if row.series.n_seeds else " (no runs)")
    return [label, _seeds_text(row.series), str(row.steps or "-"), *(cell_text(e) for e in row.cells)]


def markdown(table: TableSpec, result: ExperimentResult, table_rows: list[Row]) -> str:
    headers = _headers(table)
    lines = [
        f"### {_caption(table, result, table_rows)}",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "---|" * len(headers),
    ]
    lines += ["| " + " | ".join(_cells(row)) + " |" for row in table_rows]
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    replacements = (
        ("\\", r"\textbackslash{}"),
        ("&", r"\&"),
        ("%", r"\%"),
        ("_", r"\_"),
        ("#", r"\#"),
        ("±", r"$\pm$"),
    )
    for char, escaped in replacements:
        text = text.replace(char, escaped)
    return text


def latex(table: TableSpec, result: ExperimentResult, table_rows: list[Row]) -> str:
    headers = _headers(table)
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        r"\scriptsize",
        rf"\caption{{{_tex(_caption(table, result, table_rows))} {_tex(DEFINITIONS)}}}",
        rf"\label{{tab:{table.name}}}",
        r"\begin{tabular}{l" + "r" * (len(headers) - 1) + "}",
        r"\toprule",
        " & ".join(_tex(h) for h in headers) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(_tex(c) for c in _cells(row)) + r" \\" for row in table_rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def write(results: dict[str, ExperimentResult], out_dir: Path) -> list[Path]:
    """tables.md, tables.tex (booktabs) and summary.csv for the experiments present in ``results``."""
    present = [t for t in table_specs() if t.experiment in results]
    md = ["# Tables", "", DEFINITIONS, ""]
    tex = ["% Generated by mask.reports (make figures). Needs \\usepackage{booktabs}.", ""]
    csv_rows = []
    for table in present:
        result = results[table.experiment]
        table_rows = rows(table, result)
        md.append(markdown(table, result, table_rows))
        tex.append(latex(table, result, table_rows))
        for row in table_rows:
            for column, e in zip(table.columns, row.cells):
                csv_rows.append(
                    {
                        "table": table.name,
                        "experiment": table.experiment,
                        "profile": result.profile,
                        "series": row.series.label,
                        "algo": row.series.algo,
                        "metric": column.metric,
                        "summary": column.summary,
                        "n_seeds": e.n[0],
                        "mean": e.value,
                        "std": e.std,
                        "ci_lo": e.lo,
                        "ci_hi": e.hi,
                        "numerics": numerics_counts(row.series.runs),
                    }
                )
    paths = [out_dir / "tables.md", out_dir / "tables.tex", out_dir / "summary.csv"]
    paths[0].write_text("\n".join(md))
    paths[1].write_text("\n".join(tex))
    with paths[2].open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(csv_rows[0]) if csv_rows else ["table"])
        writer.writeheader()
        writer.writerows(csv_rows)
    return paths
