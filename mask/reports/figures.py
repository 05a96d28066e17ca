"""The figures: each function draws one figure from aggregated results and writes it as PNG and PDF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from mask import schema
from mask.reports import catalog, k_ablation, style
from mask.reports.aggregate import ExperimentResult, Series, curve
from mask.reports.k_ablation import ALGO_NAMES, KAblation
from mask.traces import GrantShare, Trace

WIN_LABEL = "test group-win rate (groups won per episode, 0-2)"
OPTIMAL_WIN = 2.0


def _legend_label(series: Series) -> str:
    return f"{series.label} (n={series.n_seeds})"


def _draw_curves(ax, result: ExperimentResult, metric: str) -> list:
    """Mean line and std band of every series; series without runs (or without the metric) as absent.

    Returns the legend handles. Runs outside the declared series are drawn dash-dotted."""
    handles = []
    for series in result.series:
        c = curve(series, metric, result.interval) if series.n_seeds else None
        if c is None:
            why = f"no {metric} logged" if series.n_seeds else "no runs"
            handles.append(style.absent_handle(series.label, series.algo, why))
            continue
        dashes = style.EXTRA_LINESTYLE if series.spec is None else style.linestyle(series.erasure)
        colour = style.color(series.algo)
        marker = "o" if c.steps.size <= style.MARKERS_UP_TO else None  # few evaluations: show each one
        (line,) = ax.plot(
            c.steps,
            c.mean,
            label=_legend_label(series),
            linewidth=1.4,
            color=colour,
            linestyle=dashes,
            marker=marker,
            markersize=3,
        )
        style.std_band(ax, c.steps, c.mean, c.std, colour)
        handles.append(line)
    style.steps_axis(ax)
    return handles


def _std(values: np.ndarray) -> float:
    """Std over seeds (ddof = 1); 0 for a single seed, which then draws no error bar."""
    return float(values.std(ddof=1)) if values.size > 1 else 0.0


def _band_note(result: ExperimentResult) -> str:
    if not any(s.n_seeds for s in result.series):
        return f"no runs of {result.spec.name} for this profile (make reproduce PROFILE={result.profile})"
    return (
        f"mean ± std over seeds (band); evaluations binned to the {style.steps_label(result.interval)}-step "
        "test interval"
    )


@style.styled
def fig2(result: ExperimentResult, out_dir: Path) -> list[Path]:
    fig, ax = style.new_figure(6.4, 4.2)
    handles = _draw_curves(ax, result, schema.M_TEST_WIN_GROUP)
    handles.append(
        ax.axhline(
            OPTIMAL_WIN,
            color="0.5",
            linewidth=0.8,
            linestyle=":",
            zorder=0,
            label="optimum (both groups win)",
        )
    )
    ax.set_ylim(-0.05, OPTIMAL_WIN + 0.1)
    ax.set_ylabel(WIN_LABEL)
    fig.legend(handles=handles, loc="outside lower center", ncols=3, frameon=False)
    ax.set_title(
        style.title(
            f"Figure 2. {result.spec.env_label}: test group-win rate",
            result.profile,
            result.seed_counts(),
            _band_note(result),
        )
    )
    return style.save(fig, out_dir, "fig2_hallway_group")


@style.styled
def fig3(result: ExperimentResult, out_dir: Path) -> list[Path]:
    fig, (ax_ret, ax_crash) = style.new_figure(9.6, 4.2, ncols=2)
    handles = _draw_curves(ax_ret, result, schema.M_TEST_RETURN)
    ax_ret.set_ylabel("test return (per episode)")
    ax_ret.set_title("test return")
    _draw_curves(ax_crash, result, schema.M_TEST_CRASHES)
    ax_crash.set_ylabel("crashes per episode (test)")
    ax_crash.set_ylim(bottom=0)
    ax_crash.set_title("crashes per episode (the risk)")
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    fig.suptitle(
        style.title(
            f"Figure 3. {result.spec.env_label}: test return and crashes",
            result.profile,
            result.seed_counts(),
            _band_note(result),
        )
    )
    return style.save(fig, out_dir, "fig3_macf")


@style.styled
def fig4(result: ExperimentResult, data: KAblation, out_dir: Path) -> list[Path]:
    """Figure 4 (``fig4_figure``) as PNG and PDF."""
    return style.save(fig4_figure(result, data), out_dir, k_ablation.FILE)


@style.styled
def fig4_figure(result: ExperimentResult, data: KAblation) -> Figure:
    """Left: group-win averaged over training against K, per algorithm the mean with a std error bar over seeds
    and each seed as a hollow dot beside it, MASIA (everybody transmits) as a dashed line with its std band.
    Right: the schedule's informativeness per K (``k_ablation``: the useful grant share on the contested steps
    of each run's final test episodes, beside its chance level). Artists carry a ``gid`` (``<algo>-mean``, ``<algo>-seeds``,
    ``masia-mean``, ``masia-band``, ``schedule-<algo>-...``) so that tests can find them."""
    k_values = catalog.paper().k_values
    fig, (ax, ax_s) = style.new_figure(9.6, 3.9, ncols=2, width_ratios=(1.35, 1))
    handles = [
        _k_points(ax, algo, data.win[algo], offset) for algo, offset in zip(k_ablation.by_algo(), OFFSETS)
    ]
    notes = [
        f"{ALGO_NAMES[algo]}: no runs at K = {', '.join(str(k) for k in k_values if k not in by_k)}"
        for algo, by_k in data.win.items()
        if len(by_k) < len(k_values)
    ]
    if notes:
        ax.text(
            0.01,
            0.98,
            "\n".join(notes),
            ha="left",
            va="top",
            transform=ax.transAxes,
            fontsize=7,
            color="0.35",
        )
    handles.append(_masia_level(ax, data.masia))
    handles.append(
        ax.scatter([], [], s=12, facecolors="none", edgecolors="0.4", linewidths=0.8, label="one seed")
    )
    ax.set_xticks(k_values)
    ax.set_xlim(k_values[0] - 0.5, k_values[-1] + 0.5)
    ax.set_xlabel("K (agents allowed to transmit per step, of N = 5)")
    ax.set_ylabel("group-win rate averaged over training (0-2)")
    ax.set_ylim(0, OPTIMAL_WIN + 0.1)
    ax.legend(handles=handles, loc="lower right", frameon=False, fontsize=7)
    ax.set_title(
        style.title(
            f"Figure 4. {result.spec.env_label}: effect of K",
            result.profile,
            result.seed_counts(),
            "mean ± std over seeds of each seed's average over training",
        )
    )
    _schedule_panel(ax_s, data.schedule)
    return fig


OFFSETS = (-0.08, 0.08)  # x offsets of MASK's and Random-K's points at each K (the seeds' dots: 2.2x)


def _k_points(ax, algo: str, by_k: dict[int, np.ndarray], offset: float):
    """One algorithm's mean ± std over seeds at each K that has runs, and each seed's dot; the legend handle."""
    if not by_k:
        return style.absent_handle(ALGO_NAMES[algo], algo)
    ks = sorted(by_k)
    handle = ax.errorbar(
        [k + offset for k in ks],
        [by_k[k].mean() for k in ks],
        yerr=[_std(by_k[k]) for k in ks],
        color=style.color(algo),
        marker="o",
        capsize=3,
        linewidth=1.4,
        label=ALGO_NAMES[algo],
    )
    handle.lines[0].set_gid(f"{algo}-mean")
    _seed_dots(ax, by_k, offset, style.color(algo), f"{algo}-seeds")
    return handle


def _masia_level(ax, masia: np.ndarray):
    """MASIA's mean over seeds as a dashed line across the panel, its std over seeds as a band; the handle."""
    if not masia.size:
        return style.absent_handle("MASIA", "masia")
    mean, std = masia.mean(), _std(masia)
    line = ax.axhline(
        mean,
        color=style.color("masia"),
        linestyle="--",
        linewidth=1.2,
        label=f"MASIA, all transmit (n={masia.size}): mean ± std",
        gid="masia-mean",
    )
    ax.axhspan(
        mean - std,
        mean + std,
        color=style.color("masia"),
        alpha=style.BAND_ALPHA,
        linewidth=0,
        gid="masia-band",
    )
    return line


def _seed_dots(ax, values: dict[int, np.ndarray], offset: float, colour: str, gid: str) -> None:
    """Every seed's value at each K, small hollow dots just outside the mean's marker (one artist)."""
    points = [(k + 2.2 * offset, y) for k in sorted(values) for y in values[k]]
    if points:
        ax.scatter(
            *zip(*points), s=12, facecolors="none", edgecolors=colour, linewidths=0.8, zorder=3, gid=gid
        )


def _schedule_panel(ax, schedule: dict[str, dict[int, list[GrantShare]]]) -> None:
    """Per algorithm, the mean useful grant share over seeds at each K (solid, each seed a dot) and the mean
    chance level of the same episodes (dotted)."""
    k_values = catalog.paper().k_values
    drawn = False
    for offset, algo in zip(OFFSETS, k_ablation.by_algo()):
        by_k = schedule.get(algo, {})
        ks = sorted(by_k)
        if not ks:
            continue
        drawn = True
        granted = {k: np.array([s.granted for s in by_k[k]]) for k in ks}
        ax.plot(
            [k + offset for k in ks],
            [granted[k].mean() for k in ks],
            color=style.color(algo),
            marker="o",
            linewidth=1.4,
            label=f"{ALGO_NAMES[algo]}: its grants",
            gid=f"schedule-{algo}-granted",
        )
        _seed_dots(ax, granted, offset, style.color(algo), f"schedule-{algo}-seeds")
        ax.plot(
            [k + offset for k in ks],
            [np.mean([s.chance for s in by_k[k]]) for k in ks],
            color=style.color(algo),
            linestyle=":",
            linewidth=1.0,
            label=f"{ALGO_NAMES[algo]}: chance (a random grant)",
            gid=f"schedule-{algo}-chance",
        )
    if drawn:
        ax.text(k_values[0], 0.5, "nothing\ngranted", ha="center", va="center", fontsize=7, color="0.35")
    else:
        ax.text(
            0.5,
            0.5,
            "no schedule of Figure 4's runs with a contested step",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
    ax.set_xticks(k_values)
    ax.set_xlim(k_values[0] - 0.5, k_values[-1] + 0.5)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("K")
    ax.set_ylabel("share of grants to useful agents\n(group open, agent away from the goal)")
    ax.set_title(
        "Who is granted when it matters\n(contested steps of each run's final test episodes)", fontsize=9
    )
    if drawn:
        ax.legend(loc="lower right", frameon=False, fontsize=7)


@style.styled
def erasure(result: ExperimentResult, out_dir: Path) -> list[Path]:
    """MASK (K=4) with and without erasure: final group-win and post-erasure communication rate."""
    p = catalog.paper()
    panels = (
        (schema.M_TEST_WIN_GROUP, "final group-win rate (0-2)", {p.mask_k4: 2.0, p.mask_k4_erasure: 1.9}),
        (
            schema.M_TEST_COMM_RATE,
            "post-erasure communication rate\n(fraction of agent-steps)",
            {p.mask_k4_erasure: 0.6},
        ),
    )
    fig, axes = style.new_figure(6.4, 3.4, ncols=2)
    for ax, (metric, ylabel, paper) in zip(axes, panels):
        for x, spec in enumerate((p.mask_k4, p.mask_k4_erasure)):
            series = result.get(spec)
            values = series.per_seed(metric, "final")
            if values.size:
                ax.bar(
                    x,
                    values.mean(),
                    yerr=_std(values),
                    capsize=4,
                    color=style.color("mask"),
                    alpha=1.0 if x == 0 else 0.55,
                    hatch=None if x == 0 else "//",
                    edgecolor="white",
                )
                ax.plot(np.full(values.size, x), values, "o", color="black", markersize=3)
            else:
                ax.text(x, 0.02, "no runs", ha="center", va="bottom", color="0.35")
            if spec in paper:
                ax.plot([x - 0.4, x + 0.4], [paper[spec]] * 2, color="black", linestyle=":", linewidth=1.2)
        ax.set_xticks(
            [0, 1],
            [f"{result.get(s).label}\n(n={result.get(s).n_seeds})" for s in (p.mask_k4, p.mask_k4_erasure)],
        )
        ax.set_ylabel(ylabel)
        ax.set_xlim(-0.6, 1.6)
        ax.set_ylim(bottom=0)
    axes[0].plot([], [], color="black", linestyle=":", label="paper's value")
    axes[0].plot([], [], "o", color="black", markersize=3, label="seeds")
    fig.legend(loc="outside lower center", ncols=2, frameon=False)
    fig.suptitle(
        style.title(
            "Erasure channel (p = 0.7), Hallway Group",
            result.profile,
            result.seed_counts(),
            "final values (last 10% of training), mean ± std over seeds",
        )
    )
    return style.save(fig, out_dir, "fig_erasure")


@style.styled
def schedule_raster(trace: Trace | None, note: str, profile: str, out_dir: Path) -> list[Path]:
    """Who transmits at each step of one episode, cells coloured by the agent's A-SIG score."""
    fig, ax = style.new_figure(7.2, 3.2)
    if trace is None or trace.scores is None:
        style.absent_panel(ax, note)
    else:
        steps = np.arange(trace.n_steps)
        image = ax.imshow(
            trace.scores.T,
            aspect="auto",
            cmap=style.SCORE_CMAP,
            interpolation="nearest",
            extent=(-0.5, trace.n_steps - 0.5, trace.n_agents - 0.5, -0.5),
        )
        fig.colorbar(image, ax=ax, label="importance score $c_i^t$")
        ax.grid(False)
        if trace.transmit is not None:
            t, i = np.nonzero(trace.transmit)
            ax.plot(steps[t], i, "o", color="white", markeredgecolor="black", markersize=4, label="transmits")
        if trace.scheduled is not None and trace.transmit is not None:
            t, i = np.nonzero(trace.scheduled & ~trace.transmit)
            ax.plot(
                steps[t],
                i,
                "x",
                color=style.OKABE_ITO["vermillion"],
                markersize=5,
                markeredgewidth=1.5,
                label="scheduled, score erased (cannot transmit)",
            )
        ax.set_yticks(range(trace.n_agents), [f"agent {i}" for i in range(trace.n_agents)])
        ax.set_xlabel("episode step")
        fig.legend(loc="outside lower center", ncols=2, frameon=False)
    ax.set_title(style.title("A-SIG schedule of one greedy episode", profile, "1 seed", note), loc="left")
    return style.save(fig, out_dir, "fig_schedule_raster")


@style.styled
def macf_trajectories(traces: list[tuple[Trace | None, str]], profile: str, out_dir: Path) -> list[Path]:
    """Position and speed of both cars against time, one column per (trace or None, note saying whose)."""
    fig, axes = style.new_figure(
        4.0 * len(traces), 4.6, nrows=2, ncols=len(traces), sharex="col", squeeze=False
    )
    car_styles = ("-", "--")
    for col, (trace, note) in enumerate(traces):
        ax_pos, ax_vel = axes[0, col], axes[1, col]
        ax_pos.set_title(note, fontsize=8)
        if trace is None or trace.positions is None or trace.velocities is None:
            style.absent_panel(ax_pos, "no trace with positions")
            style.absent_panel(ax_vel, "no trace with velocities")
            continue
        colour = style.color(trace.algo)
        for i in range(trace.n_agents):
            ax_pos.plot(trace.time, trace.positions[:, i], car_styles[i % 2], color=colour, label=f"car {i}")
            ax_vel.plot(trace.time, trace.velocities[:, i], car_styles[i % 2], color=colour, label=f"car {i}")
        for ax, key, name in (
            (ax_pos, "goal", "goal"),
            (ax_vel, "speed_limit", "speed limit (crash risk above)"),
        ):
            if key in trace.env_params:
                ax.axhline(trace.env_params[key], color="0.4", linestyle=":", linewidth=1, label=name)
        ax_pos.set_ylabel("position (track units)")
        ax_vel.set_ylabel("speed (track units / s)")
        ax_vel.set_xlabel("time (s)" if trace.dt else "episode step")
        ax_pos.legend(loc="lower right", frameon=False)
        ax_vel.legend(loc="lower right", frameon=False)
    fig.suptitle(style.title("MACF: car trajectories of one greedy episode", profile, "1 seed each"))
    return style.save(fig, out_dir, "fig_macf_trajectories")
