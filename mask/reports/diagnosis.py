"""Why a MASK run plateaus at a group-win of 1.0 on Hallway Group: two runs side by side, one column each.

Default runs (picked from the store by tags, both FINISHED, of the profile and results version):

- the Figure 2 MASK (K=4) run of the seed whose final test group-win is lowest (a plateaued seed), among the
  runs the Figure 2 file declares now (MASK's current defaults: loss balance + silence flag);
- the component-ladder run (``studies/ablation_mask_components.toml``) with the highest final test group-win
  among the series whose label starts with ``FIX_PREFIX`` (MASK with a fix).

Rows of ``diagnosis_plateau.png`` / ``.pdf``:

(a) the test group-win over training. The evaluation logs the mean over episodes only, not which group won; with
    two groups it also logs how often both did (``test/battle_won_mean``), so the share of test episodes in which
    exactly one group won is ``win_group - 2 * battle_won``. Which group it was comes from the traced episode
    (below): its per-group outcome is written in the panel.
(b) which agents the arbiter grants the channel at each step of the traced greedy episode (the run's
    ``traces/episode.json``, played by the final policy), agents grouped by their group, frozen agents (a closed
    group's members) shaded, and the step at which each group won or failed;
(c) the A-SIG scores of that episode, one line per agent;
(d) the learner's gradient measurements over training (``train/grad_rl_share_*``: the RL loss's share of the
    gradient on the encoder and scorer; ``train/grad_cos_*``: the cosine between the RL and representation
    gradients; ``train/repr_weight``: the weight of L_repr). Runs made before these were logged say so.

``diagnosis_plateau.md`` names the two runs, the traced episode's per-group outcome, and what the figure could not
draw because the store does not hold it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from mask import experiments, schema
from mask.reports import catalog, style
from mask.reports.ablation import THRESHOLD, first_reach
from mask.reports.aggregate import series_key, summarize
from mask.reports.ladder import LADDER_FILES
from mask.reports.queries import fetch_trace, history, profile_runs
from mask.traces import TRACE_ARTIFACT

NAME = "diagnosis_plateau"
FIX_PREFIX = "MASK +"
W, BOTH = schema.M_TEST_WIN_GROUP, schema.M_TEST_BATTLE_WON
GRAD_METRICS = {  # metric -> (legend label, colour, line style)
    schema.train_metric("grad_rl_share_encoder"): ("RL share, encoder", "blue", "-"),
    schema.train_metric("grad_rl_share_scorer"): ("RL share, scorer", "blue", "--"),
    schema.train_metric("grad_cos_encoder"): ("cos(g_RL, g_repr), encoder", "orange", "-"),
    schema.train_metric("grad_cos_scorer"): ("cos(g_RL, g_repr), scorer", "orange", "--"),
}
REPR_WEIGHT = schema.train_metric("repr_weight")
GROUP_COLOURS = ("blue", "vermillion", "bluish_green", "reddish_purple", "orange", "sky_blue")
# Hallway Group's default groups (mask/envs/hallway.py), for runs that logged no env.group_ids.
DEFAULT_GROUP_IDS = (0, 0, 1, 1, 1)
_MOVE = np.array([0, -1, 1])  # Hallway action -> position change (mask/envs/hallway.py)
# Legends below their panel, so that they never cover a curve.
BELOW = {"loc": "upper left", "bbox_to_anchor": (0, -0.22), "ncols": 2, "frameon": False, "fontsize": 7}


@dataclass
class Column:
    """One run of the figure: who it is, its histories, its traced episode (None when it has none)."""

    role: str  # what the column stands for ("plateaued seed", ...)
    run_id: str | None = None
    run_key: str = ""  # the run key (stable across stores: an imported run has a new MLflow run id)
    experiment: str = ""
    label: str = ""
    seed: str = ""
    numerics: str = ""  # the run's numerics tag (schema.TAG_NUMERICS; "none": made before it was recorded)
    histories: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    group_ids: tuple[int, ...] | None = None
    group_ids_note: str = ""
    trace: dict | None = None
    missing: list[str] = field(default_factory=list)  # what the store does not hold for this column

    @property
    def final(self) -> float:
        return summarize(*self.histories[W], "final") if W in self.histories else math.nan

    @property
    def heading(self) -> str:
        if self.run_id is None:
            return f"{self.role}: no run"
        final = f", final group-win {self.final:.2f}" if W in self.histories else ""
        return f"{self.role}: {self.experiment}, {self.label}, seed {self.seed}{final}"


# ---- choosing the runs -------------------------------------------------------------------------------


def _final_win(client, run) -> float | None:
    steps, values = history(client, run.info.run_id, W)
    return summarize(steps, values, "final") if steps.size else None


def _seed_key(run) -> tuple[int, str]:
    seed = run.data.tags.get(schema.TAG_SEED, "")
    return (int(seed), "") if seed.lstrip("-").isdigit() else (0, seed)


def plateaued_run(client, profile: str, current_only: bool = True) -> str | None:
    """The Figure 2 MASK (K=4) run with the lowest final test group-win (ties: the lowest seed)."""
    p = catalog.paper()
    scored = [
        (final, _seed_key(run), run.info.run_id)
        for run in profile_runs(client, p.fig2.name, profile, current_only, finished_only=True)
        if p.mask_k4.matches(series_key(run.data.tags)) and (final := _final_win(client, run)) is not None
    ]
    return min(scored)[2] if scored else None


def best_fix_run(client, profile: str, current_only: bool = True) -> str | None:
    """The ladder run with the highest final test group-win among the series whose label starts with
    ``FIX_PREFIX`` (ties: the series label, then the lowest seed)."""
    ladder = experiments.load_experiment(LADDER_FILES[0]).name
    scored = [
        (-final, run.data.tags.get(schema.TAG_SERIES, ""), _seed_key(run), run.info.run_id)
        for run in profile_runs(client, ladder, profile, current_only, finished_only=True)
        if run.data.tags.get(schema.TAG_SERIES, "").startswith(FIX_PREFIX)
        and (final := _final_win(client, run)) is not None
    ]
    return min(scored)[3] if scored else None


def load_column(client, role: str, run_id: str | None, why_none: str) -> Column:
    """Everything the figure draws of one run (``run_id`` None: a column saying ``why_none``)."""
    col = Column(role)
    if run_id is None:
        col.missing.append(why_none)
        return col
    run = client.get_run(run_id)
    tags = run.data.tags
    col.run_id = run_id
    col.run_key = tags.get(schema.TAG_RUN_KEY, run_id[:8])
    exp = client.get_experiment(run.info.experiment_id)
    col.experiment = exp.name if exp else tags.get(schema.TAG_EXPERIMENT, "?")
    col.label = tags.get(schema.TAG_SERIES, tags.get(schema.TAG_ALGO, "?"))
    col.seed = tags.get(schema.TAG_SEED, "?")
    col.numerics = tags.get(schema.TAG_NUMERICS, "none")
    for key in (W, BOTH, *GRAD_METRICS, REPR_WEIGHT):
        if key in run.data.metrics:
            col.histories[key] = history(client, run_id, key)
    if W not in col.histories:
        col.missing.append(f"no {W} logged")
    if not any(k in col.histories for k in (*GRAD_METRICS, REPR_WEIGHT)):
        col.missing.append("gradient measurements (train/grad_*, train/repr_weight) not logged by this run")
    col.trace = fetch_trace(client, run_id)
    if col.trace is None:
        col.missing.append(f"no {TRACE_ARTIFACT}: no schedule, scores or per-group outcome")
    raw = run.data.params.get("env.group_ids")
    if raw:
        col.group_ids = tuple(int(g) for g in raw.strip("[]()").split(",") if g.strip())
    elif col.trace is not None and col.trace.get("n_agents") == len(DEFAULT_GROUP_IDS):
        col.group_ids = DEFAULT_GROUP_IDS
        col.group_ids_note = "groups: Hallway Group's default (the run logged no env.group_ids)"
    return col


# ---- the traced episode ------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroupOutcome:
    group: int
    agents: tuple[int, ...]
    outcome: str  # "won" | "failed" | "open at the end"
    step: int | None  # the episode step whose action closed the group

    def describe(self) -> str:
        who = f"group {self.group} (agents {', '.join(map(str, self.agents))})"
        return f"{who} {self.outcome}" + (f" at step {self.step}" if self.step is not None else "")


def group_outcomes(obs, actions, group_ids: Sequence[int]) -> list[GroupOutcome]:
    """Each group's outcome in a traced Hallway Group episode, replayed from the observations ``[T][N][2]``
    (position, active) and actions ``[T][N]``: a group closes at the first step after which one of its members
    stands at the goal (position 0); it won if all of them do. Simultaneous arrivals (penalised, their wins not
    counted) are reported as won."""
    obs = np.asarray(obs, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.int64)
    gids = np.asarray(group_ids, dtype=np.int64)
    groups = sorted(set(gids.tolist()))
    closed: dict[int, tuple[str, int]] = {}
    for t in range(obs.shape[0]):
        moved = np.maximum(obs[t, :, 0] + _MOVE[actions[t]] * obs[t, :, 1], 0)
        for g in groups:
            if g in closed:
                continue
            at_goal = moved[gids == g] == 0
            if at_goal.all():
                closed[g] = ("won", t)
            elif at_goal.any():
                closed[g] = ("failed", t)
    out = []
    for g in groups:
        outcome, step = closed.get(g, ("open at the end", None))
        out.append(GroupOutcome(g, tuple(int(i) for i in np.flatnonzero(gids == g)), outcome, step))
    return out


def _outcomes(col: Column) -> list[GroupOutcome] | None:
    if col.trace is None or col.group_ids is None or col.trace.get("env") != "hallway_group":
        return None
    if len(col.group_ids) != col.trace["n_agents"]:
        return None
    return group_outcomes(col.trace["obs"], col.trace["actions"], col.group_ids)


# ---- the figure --------------------------------------------------------------------------------------


def _group_colour(g: int) -> str:
    return style.OKABE_ITO[GROUP_COLOURS[g % len(GROUP_COLOURS)]]


def _panel_win(ax, col: Column) -> None:
    if W not in col.histories:
        style.absent_panel(ax, "no test group-win logged" if col.run_id else col.missing[0])
        return
    steps, values = col.histories[W]
    ax.plot(steps, values, color=style.color("mask"), linewidth=1.8, label="groups won per episode (0-2)")
    n_groups = len(set(col.group_ids)) if col.group_ids else None
    if BOTH in col.histories and n_groups == 2:
        b_steps, both = col.histories[BOTH]
        common, i, j = np.intersect1d(steps, b_steps, return_indices=True)
        ax.plot(
            b_steps, both, color="0.25", linewidth=1.0, linestyle="--", label="share of episodes: both won"
        )
        ax.plot(
            common,
            values[i] - 2 * both[j],
            color="0.25",
            linewidth=1.0,
            linestyle=":",
            label="share of episodes: exactly one won",
        )
    ax.axhline(THRESHOLD, color="0.5", linestyle=":", linewidth=0.8, label=f"threshold {THRESHOLD}")
    ax.set_ylim(-0.05, 2.1)
    ax.set_ylabel("(a) test group-win")
    style.steps_axis(ax)
    reach = first_reach(steps, values)
    ax.legend(
        title=f"first step >= {THRESHOLD}: {style.steps_label(reach) if reach is not None else 'never'}",
        title_fontsize=7,
        **BELOW,
    )


def _agent_order(col: Column, n: int) -> list[int]:
    gids = col.group_ids if col.group_ids and len(col.group_ids) == n else (0,) * n
    return sorted(range(n), key=lambda i: (gids[i], i))


def _agent_label(col: Column, i: int) -> str:
    if col.group_ids and len(col.group_ids) > i:
        return f"agent {i} (group {col.group_ids[i]})"
    return f"agent {i}"


def _panel_schedule(ax, col: Column) -> None:
    trace = col.trace
    if trace is None or trace.get("scheduled") is None:
        style.absent_panel(ax, "no traced episode with a schedule" if col.run_id else "no run")
        return
    scheduled = np.asarray(trace["scheduled"], dtype=bool)  # [T, N]
    n_steps, n = scheduled.shape
    obs = np.asarray(trace["obs"], dtype=np.float64)
    active = obs[:, :, 1] > 0.5 if obs.ndim == 3 and obs.shape[2] >= 2 else np.ones_like(scheduled)
    order = _agent_order(col, n)
    gids = col.group_ids if col.group_ids and len(col.group_ids) == n else (0,) * n
    image = np.ones((n, n_steps, 3))
    for row, i in enumerate(order):
        colour = np.array(to_rgb(_group_colour(gids[i])))
        for t in range(n_steps):
            if scheduled[t, i]:
                image[row, t] = colour if active[t, i] else 0.55 * colour + 0.45
            elif not active[t, i]:
                image[row, t] = 0.85
    ax.imshow(image, aspect="auto", interpolation="nearest", extent=(-0.5, n_steps - 0.5, n - 0.5, -0.5))
    ax.grid(False)
    ax.set_yticks(range(n), [_agent_label(col, i) for i in order], fontsize=7)
    for row in range(1, n):  # a line between groups
        if gids[order[row]] != gids[order[row - 1]]:
            ax.axhline(row - 0.5, color="black", linewidth=1.0)
    for o in _outcomes(col) or []:
        if o.step is None:
            continue
        rows = [order.index(i) for i in o.agents]
        ax.plot([o.step + 0.5] * 2, [min(rows) - 0.5, max(rows) + 0.5], color="black", linewidth=2.0)
        left = o.step > n_steps - 3  # near the right edge: the word goes left of the line
        x = o.step + (0.3 if left else 0.7)
        ax.text(x, min(rows) - 0.3, o.outcome, fontsize=7, va="top", ha="right" if left else "left")
    if trace.get("transmit") is not None:
        lost = scheduled & ~np.asarray(trace["transmit"], dtype=bool)
        t, i = np.nonzero(lost)
        ax.plot(t, [order.index(a) for a in i], "x", color="black", markersize=4, label="score erased")
    ax.set_xlabel("episode step (traced greedy episode)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("(b) channel granted")
    when = (
        f" (policy after {style.steps_label(trace['t_env'])} steps)" if trace.get("t_env") is not None else ""
    )
    outcomes = _outcomes(col)
    summary = "\n" + "; ".join(o.describe() for o in outcomes) if outcomes else ""
    ax.set_title(f"traced greedy episode{when}{summary}", fontsize=7.5, loc="left")
    handles = [
        Patch(color=_group_colour(0), label="granted (colour: group)"),
        Patch(color=0.55 * np.array(to_rgb(_group_colour(0))) + 0.45, label="granted, agent frozen"),
        Patch(facecolor="white", edgecolor="0.6", label="not granted"),
        Patch(color="0.85", label="not granted, frozen"),
    ]
    ax.legend(handles=handles, **BELOW)


def _panel_scores(ax, col: Column) -> None:
    trace = col.trace
    if trace is None or trace.get("scores") is None:
        style.absent_panel(ax, "no A-SIG scores traced" if col.run_id else "no run")
        return
    scores = np.asarray(trace["scores"], dtype=np.float64)
    n = scores.shape[1]
    gids = col.group_ids if col.group_ids and len(col.group_ids) == n else (0,) * n
    dashes = ("-", "--", ":", "-.")
    seen: dict[int, int] = {}
    for i in _agent_order(col, n):
        j = seen[gids[i]] = seen.get(gids[i], -1) + 1
        ax.plot(
            np.arange(scores.shape[0]),
            scores[:, i],
            color=_group_colour(gids[i]),
            linestyle=dashes[j % 4],
            linewidth=1.2,
            marker="o",
            markersize=2.5,
            label=_agent_label(col, i),
        )
    ax.set_xlabel("episode step (traced greedy episode)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("(c) A-SIG score $c_i^t$")
    ax.legend(**{**BELOW, "ncols": 3})


def _panel_grads(ax, col: Column, xlim) -> None:
    drawn = [k for k in GRAD_METRICS if k in col.histories]
    if not drawn and REPR_WEIGHT not in col.histories:
        style.absent_panel(
            ax, "not logged by this run\n(made before the gradient measurements)" if col.run_id else "no run"
        )
        return
    for key in drawn:
        label, colour, dash = GRAD_METRICS[key]
        ax.plot(
            *col.histories[key], color=style.OKABE_ITO[colour], linestyle=dash, linewidth=1.2, label=label
        )
    ax.set_ylim(-1.05, 1.05)
    ax.axhline(0, color="0.5", linewidth=0.6)
    ax.set_ylabel("(d) gradient share / cosine")
    style.steps_axis(ax)
    if xlim is not None:
        ax.set_xlim(xlim)
    handles, labels = ax.get_legend_handles_labels()
    if REPR_WEIGHT in col.histories:
        twin = ax.twinx()
        steps, weight = col.histories[REPR_WEIGHT]
        (line,) = twin.plot(
            steps, weight, color="0.2", linewidth=1.0, linestyle="-.", label="repr_weight (right)"
        )
        if np.all(weight > 0) and weight.max() / weight.min() > 10:
            twin.set_yscale("log")
        twin.set_ylabel("L_repr weight")
        twin.grid(False)
        handles, labels = [*handles, line], [*labels, line.get_label()]
    ax.legend(handles, labels, **BELOW)


@style.styled
def figure(columns: list[Column], profile: str, out_dir: Path) -> list[Path]:
    fig, axes = style.new_figure(5.6 * len(columns), 11.5, nrows=4, ncols=len(columns), squeeze=False)
    steps = [col.histories[W][0] for col in columns if W in col.histories]
    xlim = (0, max(int(s[-1]) for s in steps) * 1.02) if steps else None
    for c, col in enumerate(columns):
        axes[0, c].set_title(col.heading, fontsize=8, loc="left", wrap=True)
        _panel_win(axes[0, c], col)
        if xlim is not None and W in col.histories:
            axes[0, c].set_xlim(xlim)
        _panel_schedule(axes[1, c], col)
        _panel_scores(axes[2, c], col)
        _panel_grads(axes[3, c], col, xlim)
    fig.suptitle(
        style.title(
            "Hallway Group plateau diagnosis: a plateaued MASK seed beside the best fixed one",
            profile,
            "1 seed per column",
            "(a) over training; (b), (c) the traced greedy episode of the final policy; (d) over training",
        )
    )
    return style.save(fig, out_dir, NAME)


# ---- the report --------------------------------------------------------------------------------------


def markdown(columns: list[Column], profile: str) -> str:
    lines = [
        f"# Hallway Group plateau diagnosis [profile: {profile}]",
        "",
        (
            f"`{NAME}.png`: one column per run. (a) test group-win over training; with two groups the share of test "
            "episodes in which both groups won (`test/battle_won_mean`) and in which exactly one did "
            "(group-win - 2 x both). (b) which agents the arbiter granted the channel at each step of the traced "
            "greedy episode (final policy), grouped by group, frozen agents shaded, with the step each group closed. "
            "(c) the A-SIG scores of that episode. (d) the RL loss's share of the gradient on the encoder and "
            "scorer, the cosine between the two losses' gradients, and the weight of L_repr, over training."
        ),
        "",
        "| column | run key | experiment | series | seed | numerics | final group-win | first step >= 1.9 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for col in columns:
        if col.run_id is None:
            lines.append(f"| {col.role} | none | | | | | | |")
            continue
        final, reach = "-", "-"
        if W in col.histories:
            final = f"{col.final:.2f}"
            hit = first_reach(*col.histories[W])
            reach = style.steps_label(hit) if hit is not None else "never"
        lines.append(
            f"| {col.role} | `{col.run_key}` | {col.experiment} | {col.label} | {col.seed} | {col.numerics} | "
            f"{final} | {reach} |"
        )
    lines += ["", "Traced episode, per group:", ""]
    for col in columns:
        outcomes = _outcomes(col)
        if outcomes:
            when = col.trace.get("t_env")
            after = f" (policy after {when:,} steps)" if when is not None else ""
            lines.append(f"- {col.role}{after}: " + "; ".join(o.describe() for o in outcomes) + ".")
        else:
            lines.append(f"- {col.role}: no per-group outcome (no traced Hallway Group episode).")
        if col.group_ids_note:
            lines.append(f"  ({col.group_ids_note}.)")
    lines += [
        "",
        "Not in the store, so not drawn:",
        "",
        (
            "- the group-win of each group over training: the evaluation logs the mean over episodes "
            "(`test/win_group_mean`, `test/battle_won_mean`), not which group won; only the traced episode, played "
            "once by the final policy, says which group."
        ),
    ]
    for col in columns:
        lines += [f"- {col.role}: {m.replace(chr(10), ' ')}." for m in col.missing]
    return "\n".join(lines) + "\n"


def write(
    client,
    profile: str,
    out_dir: Path,
    current_only: bool = True,
    run_ids: Sequence[str | None] | None = None,
) -> list[Path]:
    """The diagnosis figure and its note for two runs (``run_ids``; a None entry or no ``run_ids``: the default
    run of that column, module docstring). Nothing is written when neither column has a run."""
    given = list(run_ids) if run_ids is not None else [None, None]
    given += [None] * (2 - len(given))
    plateaued = given[0] or plateaued_run(client, profile, current_only)
    fixed = given[1] or best_fix_run(client, profile, current_only)
    if plateaued is None and fixed is None:
        return []
    ladder = experiments.load_experiment(LADDER_FILES[0]).name
    columns = [
        load_column(
            client,
            "plateaued seed" if given[0] is None else "run 1",
            plateaued,
            f"no finished {catalog.paper().fig2.name} {catalog.paper().mask_k4.label} run\n(profile {profile})",
        ),
        load_column(
            client,
            f"best '{FIX_PREFIX}' ladder run" if given[1] is None else "run 2",
            fixed,
            f"no finished run of a '{FIX_PREFIX} ...' series\nin {ladder}\n(profile {profile})",
        ),
    ]
    out_dir.mkdir(parents=True, exist_ok=True)
    written = figure(columns, profile, out_dir)
    path = out_dir / f"{NAME}.md"
    path.write_text(markdown(columns, profile))
    return [*written, path]
