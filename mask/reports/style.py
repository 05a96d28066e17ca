"""The one plotting style of the reports: Okabe-Ito colours fixed per algorithm, Agg rendering, PNG + PDF.

Figures are ``matplotlib.figure.Figure`` objects on an explicit Agg canvas: nothing here touches pyplot's
global state or the user's backend.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

# Okabe & Ito (2008), "Color Universal Design": distinguishable under the common colour-vision deficiencies.
OKABE_ITO = {
    "orange": "#E69F00",
    "sky_blue": "#56B4E9",
    "bluish_green": "#009E73",
    "yellow": "#F0E442",
    "blue": "#0072B2",
    "vermillion": "#D55E00",
    "reddish_purple": "#CC79A7",
    "black": "#000000",
}
ALGO_COLORS = {
    "qmix": OKABE_ITO["sky_blue"],
    "riskq": OKABE_ITO["reddish_purple"],
    "masia": OKABE_ITO["bluish_green"],
    "mask": OKABE_ITO["vermillion"],
    "random_k": OKABE_ITO["blue"],
}
OTHER_COLOR = OKABE_ITO["black"]
SCORE_CMAP = "cividis"  # perceptually uniform and colour-blind safe
RC = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.dpi": 150,
}
BAND_ALPHA = 0.2
EXTRA_LINESTYLE = "-."  # runs outside an experiment's declared series
MARKERS_UP_TO = 12  # curves with at most this many grid points mark each evaluation


def color(algo: str) -> str:
    return ALGO_COLORS.get(algo, OTHER_COLOR)


def linestyle(erasure: float | None) -> str:
    """Solid on a perfect channel, dashed under erasure (same colour: same algorithm)."""
    return "--" if erasure is not None and erasure < 1.0 else "-"


def styled(draw):
    """Run a drawing function under the report style (rcParams are read when artists are created)."""

    @functools.wraps(draw)
    def wrapper(*args, **kwargs):
        with rc_context(RC):
            return draw(*args, **kwargs)

    return wrapper


def new_figure(width: float = 6.4, height: float = 3.6, **subplots) -> tuple[Figure, object]:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(**subplots)


def std_band(ax, steps, mean, std, colour: str) -> None:
    """The mean +- one standard deviation band of a curve (left out where the deviation is undefined)."""
    band = ~np.isnan(std)
    ax.fill_between(
        steps[band], (mean - std)[band], (mean + std)[band], color=colour, alpha=BAND_ALPHA, linewidth=0
    )


def steps_axis(ax) -> None:
    """Environment steps on x, ticks as 200k / 1.5M."""
    ax.set_xlabel("environment steps")
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))


def steps_label(x: float, _pos=None) -> str:
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    if abs(x) >= 1e3:
        return f"{x / 1e3:g}k"
    return f"{x:g}"


def absent_handle(label: str, algo: str, why: str = "no runs") -> Line2D:
    """A legend entry for a series that has nothing to draw, saying why."""
    return Line2D([], [], color=color(algo), linestyle=":", alpha=0.6, label=f"{label} ({why})")


def absent_panel(ax, note: str) -> None:
    """Mark a panel whose data is missing, with the reason."""
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
    ax.text(0.5, 0.5, note, ha="center", va="center", wrap=True, transform=ax.transAxes, color="0.35")


def title(text: str, profile: str, seeds: str, note: str = "") -> str:
    """'<text> [profile: quick, 3 seeds]' with an optional second line saying what is drawn."""
    return f"{text} [profile: {profile}, {seeds}]" + (f"\n{note}" if note else "")


def save(fig: Figure, out_dir: Path, name: str) -> list[Path]:
    """PNG and PDF. The PDF without a creation date, so that the same figure is the same file (committed
    reports rebuilt from the same runs do not change)."""
    png, pdf = out_dir / f"{name}.png", out_dir / f"{name}.pdf"
    fig.savefig(png)
    fig.savefig(pdf, metadata={"CreationDate": None})
    return [png, pdf]
