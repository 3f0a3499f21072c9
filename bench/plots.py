"""Figures: outputs and inputs against time (the paper's Figures 3-8), and sweep figures.

The only module that imports pyplot; it uses the non-interactive Agg back end.

Conventions, the same in every figure:

- each controller has a fixed colour, by its name (:data:`PALETTE`: ``lqt_fl`` blue,
  ``mpc_fl`` orange, ``mpc_tsf`` green, ``sdre`` red, ``mpc_jl`` purple, ``nmpc`` brown);
  a second controller of the same name in one figure, or a controller of another name,
  takes the next free colour of :data:`EXTRA`;
- the input bounds are dark grey dashed (:data:`BOUND_STYLE`), a colour no controller has,
  with a legend entry ``input bounds``; the reference is black dashed;
- axis labels are the plant's signal names with their units (``theta1 [rad]``, from
  :func:`bench.plants.base.units`), and the bare name for a plant without units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.plants.base import label as axis_label  # noqa: E402
from bench.plants.base import units  # noqa: E402
from bench.results import atomic_write  # noqa: E402

#: Each controller's colour, by its name (matplotlib's tab10 without its grey).
PALETTE: dict[str, str] = {
    "lqt_fl": "#1f77b4",  # blue
    "mpc_fl": "#ff7f0e",  # orange
    "mpc_tsf": "#2ca02c",  # green
    "sdre": "#d62728",  # red
    "mpc_jl": "#9467bd",  # purple
    "nmpc": "#8c564b",  # brown
}
#: Colours for a second controller of one name in a figure, or one not in :data:`PALETTE`.
EXTRA: tuple[str, ...] = ("#e377c2", "#bcbd22", "#17becf", "#393b79", "#e6550d", "#637939",
                          "#7b4173", "#3182bd")
#: The reference line (black dashed) and the input bounds (dark grey dashed).
REFERENCE_STYLE = {"color": "k", "ls": "--", "lw": 0.8}
BOUND_STYLE = {"color": "0.3", "ls": (0, (6, 2)), "lw": 1.3, "zorder": 3}  # over the inputs
#: The legend entry of the input bounds.
BOUND_LABEL = "input bounds"


def colours(names) -> list[str]:
    """Return the colour of each controller of a figure, given their names in order.

    A name's :data:`PALETTE` colour, the first time it comes; else the next :data:`EXTRA`
    colour not taken in this figure (cycling when all are).
    """
    out, taken = [], set()
    extra = list(EXTRA)
    for n in names:
        c = PALETTE.get(n)
        if c is None or c in taken:
            free = [e for e in extra if e not in taken]
            c = free[0] if free else extra[len(out) % len(extra)]
        taken.add(c)
        out.append(c)
    return out


def _kind(label: str, names: dict | None) -> str:
    """Return a controller's name from its label: ``names[label]``, else the label's head."""
    if names and label in names:
        return names[label]
    return str(label).split("[", 1)[0]


@dataclass(frozen=True)
class Curves:
    """What :func:`plot_level` draws of a run: sample times, outputs and applied inputs."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray


def plot_level_task(args: tuple) -> None:
    """:func:`plot_level` on one tuple of arguments, for ``ProcessPoolExecutor.map``."""
    plot_level(*args)


def plot_level(path: Path, runs: list, plant, bounds, reference, title: str,
               names: dict | None = None) -> None:
    """Write a PNG with, per output, the output and its input for every controller.

    Parameters
    ----------
    path
        Destination PNG.
    runs, plant, bounds, reference, title, names
        As :func:`draw_level`.
    """
    fig = draw_level(runs, plant, bounds, reference, title, names)
    save(fig, path, dpi=110)


def save(fig, path: Path, dpi: int = 110) -> None:
    """Write a figure as a PNG (atomically) and close it."""
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=dpi, format="png"))
    finally:
        plt.close(fig)


def draw_level(runs: list, plant, bounds, reference, title: str, names: dict | None = None):
    """Return a figure with, per output, the output and its input for every controller.

    Parameters
    ----------
    runs
        ``(label, trajectory)`` pairs, all at the same constraint level; a trajectory is a
        :class:`~bench.simulate.Trajectory` or :class:`Curves` (``t``, ``y``, ``u``).
    plant
        The plant (for names, units and sizes).
    bounds
        The constraint level (drawn dark grey dashed, with a legend entry).
    reference
        Output reference (drawn black dashed).
    title
        Figure title.
    names
        Controller name (``mpc_fl``) of each label, for its colour (:func:`colours`); a
        label missing from it is taken as the name.

    The caller closes the figure (:func:`save` does).
    """
    n_y = plant.n_y
    y_units, u_units = units(plant, "output"), units(plant, "input")
    colour = dict(zip([lb for lb, _ in runs], colours([_kind(lb, names) for lb, _ in runs])))
    t_end = max(float(tr.t[-1]) for _, tr in runs)
    span = _interesting_span(runs, reference, t_end)
    fig, axes = plt.subplots(2, n_y, figsize=(7.5 * n_y, 6.5), squeeze=False, sharex=True)
    for i in range(n_y):
        ay, au = axes[0, i], axes[1, i]
        for lb, tr in runs:
            k = min(len(tr.t), int(np.searchsorted(tr.t, span, side="right")) + 1)  # shown part
            ay.plot(tr.t[:k], tr.y[:k, i], label=lb, lw=1.2, color=colour[lb])
            if len(tr.u):
                au.step(tr.t[:k - 1], tr.u[:k - 1, min(i, plant.n_u - 1)], where="post",
                        label=lb, lw=1.0, color=colour[lb])
        ay.axhline(reference[i], label="reference", **REFERENCE_STYLE)
        j = min(i, plant.n_u - 1)
        shown = [tr.u[:, j] for _, tr in runs if len(tr.u)]
        limits = (bounds.u_min[j], bounds.u_max[j])
        drawn = _drawn_bounds(limits, np.concatenate(shown) if shown else np.empty(0))
        for n, b in enumerate(drawn):
            au.axhline(b, label=BOUND_LABEL if n == 0 else None, **BOUND_STYLE)
        off = [b for b in limits if math.isfinite(b) and b not in drawn]
        if off:  # finite, but too far to draw beside the inputs: said in the legend
            au.plot([], [], label=f"{BOUND_LABEL} {', '.join(f'{b:g}' for b in off)} "
                    "(off the axis)", **BOUND_STYLE)
        ay.set_ylabel(axis_label(plant.output_names[i], y_units[i]))
        au.set_ylabel(axis_label(plant.input_names[j], u_units[j]))
        au.set_xlabel("time [s]")
        ay.grid(alpha=0.3)
        au.grid(alpha=0.3)
        ay.legend(loc="best", fontsize=8)
        au.legend(loc="best", fontsize=8)
    axes[0, 0].set_xlim(0, span)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _drawn_bounds(bounds, u: np.ndarray) -> list[float]:
    """Return the finite bounds near enough to the inputs ``u`` to be drawn beside them.

    A bound is drawn when it lies within the inputs' range widened by nine times that range
    (at least 1) on each side, so that the curves keep a tenth of the axis or more (the
    joint's ±4.5 beside the g = 1 variant's 0 to 0.57 N m is drawn); one far beyond (1e6,
    1e308) would squash the curves to a line, or leave no axis matplotlib can draw.
    """
    u = u[np.isfinite(u)]
    lo, hi = (float(u.min()), float(u.max())) if len(u) else (0.0, 0.0)
    margin = max(9.0 * (hi - lo), 1.0)
    return [b for b in bounds if math.isfinite(b) and lo - margin <= b <= hi + margin]


def _interesting_span(runs, reference, t_end: float, band: float = 0.02) -> float:
    """Return how much of the run to show: all of it, unless every output settles early.

    When every output of every run is within the band from some time on, show until 1.5
    times the latest such time (at least 10 s), so that the transients are visible.
    """
    latest = 0.0
    for _, tr in runs:
        for i, r in enumerate(reference):
            tol = band * abs(r - tr.y[0, i]) or band
            outside = np.nonzero(np.abs(tr.y[:, i] - r) > tol)[0]
            if len(outside) and outside[-1] == len(tr.t) - 1:
                return t_end
            if len(outside):
                latest = max(latest, float(tr.t[outside[-1] + 1]))
    return min(t_end, max(10.0, 1.5 * latest))


# --- sweep figures -------------------------------------------------------------------------
#: What a sweep figure shows: ``(column, name, unit, per output)``; the unit ``"output"`` is
#: the output's own (from the plant).
SWEEP_METRICS: tuple[tuple[str, str, str, bool], ...] = (
    ("rise_time_s", "rise time", "s", True),
    ("settling_time_s", "settling time", "s", True),
    ("overshoot", "overshoot", "output", True),
    ("rmse", "RMSE", "output", True),
    ("compute_per_step_us", "compute per step (median)", "µs", False),
)
#: The first words of a status whose numbers are not the controller's (:func:`broken`).
BROKEN = ("failed", "diverged")
#: The line styles of the constraint levels in a sweep figure, in order.
LEVEL_STYLES = ("-", "-.", ":", (0, (3, 1, 1, 1, 1, 1)))


def broken(status) -> bool:
    """Whether a run's status says it failed or diverged (its metrics are not drawn)."""
    return str(status).split(":", 1)[0].strip() in BROKEN


def _hashable(v):
    import json

    return json.dumps(v, sort_keys=True, default=str)


def _tick(v) -> str:
    """Return a swept value as a tick label (``3``, ``0.5``, ``1e+03``; a float as ``g``)."""
    return f"{v:g}" if isinstance(v, float) else str(v)


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
               for v in values)


@dataclass
class _Sweep:
    """A sweep's rows by series and output, each key's values, and each cell's rows."""

    keys: list
    values: dict  # key -> its values, sorted when numeric, else in order of appearance
    series: list  # (controller label, constraint label), in order of appearance
    outputs: list
    free: dict  # series -> the keys its runs do not depend on
    rows: dict  # (series, output) -> rows, each with every key (broadcast where it has none)


def _log_spaced(values) -> bool:
    """Whether numeric ``values`` are all positive and span two decades or more."""
    if not _numeric(values) or len(values) < 3:
        return False
    v = [float(x) for x in values]
    return min(v) > 0 and max(v) / min(v) >= 100


def _sweep(rows: list[dict], keys: list) -> _Sweep:
    """Group a sweep's metric rows; a run without a key is the same run at each of its values."""
    values = {k: {} for k in keys}
    for r in rows:
        for k in keys:
            if k in r and not (isinstance(r[k], float) and math.isnan(r[k])):
                values[k].setdefault(_hashable(r[k]), r[k])
    vals = {}
    for k, got in values.items():
        v = list(got.values())
        vals[k] = sorted(v) if _numeric(v) else v
    series, outputs, free, by = [], [], {}, {}
    for r in rows:
        s = (str(r.get("controller")), str(r.get("constraint")))
        if s not in free:
            series.append(s)
            free[s] = set()
        if r.get("output") not in outputs:
            outputs.append(r.get("output"))
        missing = [k for k in keys if k not in r or (isinstance(r[k], float)
                                                     and math.isnan(r[k]))]
        free[s].update(missing)
        combos = [{}]
        for k in missing:  # every value of a key the run does not depend on
            combos = [c | {k: v} for c in combos for v in vals[k]]
        for c in combos:
            by.setdefault((s, r.get("output")), []).append(r | c)
    return _Sweep(list(keys), vals, series, outputs, free, by)


def _unit(unit: str, plant, output) -> str:
    if unit != "output":
        return unit
    names = list(plant.output_names)
    return units(plant, "output")[names.index(output)] if output in names else ""


def _cell(rows: list[dict], metric: str) -> tuple[list[float], int, int]:
    """Return a cell's finite values, its failed or diverged runs and its runs without one."""
    vals, n_broken, n_none = [], 0, 0
    for r in rows:
        v = r.get(metric)
        if broken(r.get("status", "")):
            n_broken += 1
        elif isinstance(v, (int, float)) and math.isfinite(v):
            vals.append(float(v))
        else:
            n_none += 1
    return vals, n_broken, n_none


def sweep_figures(rows: list[dict], keys: list, plant, names: dict | None = None,
                  title: str = ""):
    """Yield ``(file name, figure)``: each metric of :data:`SWEEP_METRICS` against the sweep.

    For every sweep, ``figures/sweep_<metric>.png``: a panel per swept key (rows) and output
    (columns), a line per controller (and constraint level, by line style) in its colour
    (:func:`colours`). With more than one key, the line is the median over the runs at the
    other keys' values and the band their range. A controller the key does not vary (a
    sweep of ``mpc_fl.N`` beside ``lqt_fl``) is a flat line, said in its label. Failed or
    diverged runs are never drawn as values: each is an ``x`` at the bottom of the panel
    (with ``k/n`` when ``k`` of the cell's ``n`` runs are), and a run without the metric (an
    output that does not settle, so no settling time) is an ``o`` there.

    For a sweep of exactly two keys also ``figures/sweep_<metric>_heatmap.png``: a heat map
    per controller and level (rows) and output (columns), the first key down, the second
    across, each cell its value; failed or diverged cells hatched grey, cells without a
    value light grey, cells not in the sweep (``cases``) white.

    ``rows`` are ``metrics.csv``'s rows (dicts), with a column per sweep key; ``names``
    maps a controller label to its name, for its colour. The caller closes each figure.
    """
    sw = _sweep(rows, keys)
    have = {k for r in rows for k in r}
    for metric, what, unit, per_output in SWEEP_METRICS:
        if metric not in have:
            continue
        yield f"figures/sweep_{metric}.png", _sweep_lines(sw, metric, what, unit, per_output,
                                                          plant, names, title)
        if len(keys) == 2:
            yield (f"figures/sweep_{metric}_heatmap.png",
                   _sweep_heatmap(sw, metric, what, unit, per_output, plant, names, title))


def _series_style(sw: _Sweep, names: dict | None) -> dict:
    labels = list(dict.fromkeys(c for c, _ in sw.series))
    colour = dict(zip(labels, colours([_kind(c, names) for c in labels])))
    levels = list(dict.fromkeys(lv for _, lv in sw.series))
    return {s: (colour[s[0]], LEVEL_STYLES[levels.index(s[1]) % len(LEVEL_STYLES)],
                s[0] + (f" ({s[1]})" if len(levels) > 1 else "")) for s in sw.series}


def _sweep_lines(sw: _Sweep, metric, what, unit, per_output, plant, names, title):
    from matplotlib.lines import Line2D
    from matplotlib.transforms import blended_transform_factory

    outs = sw.outputs if per_output else sw.outputs[:1]
    style = _series_style(sw, names)
    fig, axes = plt.subplots(len(sw.keys), len(outs), figsize=(6.5 * len(outs),
                             3.8 * len(sw.keys) + 0.8), squeeze=False)
    marks = set()
    for row, key in enumerate(sw.keys):
        xs = sw.values[key]
        pos = list(xs) if _numeric(xs) else list(range(len(xs)))
        others = len(sw.keys) > 1
        for col, out in enumerate(outs):
            ax = axes[row, col]
            bottom = blended_transform_factory(ax.transData, ax.transAxes)
            for s in sw.series:
                colour, ls, lb = style[s]
                if key in sw.free[s]:
                    lb += f" (does not depend on {key})"
                cells = {x: [] for x in map(_hashable, xs)}
                for r in sw.rows.get((s, out), []):
                    cells[_hashable(r[key])].append(r)
                med, lo, hi = [], [], []
                for p, x in zip(pos, xs):
                    vals, nb, nn = _cell(cells[_hashable(x)], metric)
                    med.append(float(np.median(vals)) if vals else math.nan)
                    lo.append(min(vals) if vals else math.nan)
                    hi.append(max(vals) if vals else math.nan)
                    n = len(cells[_hashable(x)])
                    if nb:
                        marks.add("x")
                        ax.plot([p], [0.03], "x", color=colour, ms=8, mew=1.8,
                                transform=bottom, clip_on=False)
                        if n > 1:
                            ax.annotate(f"{nb}/{n}", (p, 0.03), xycoords=bottom,
                                        xytext=(4, 4), textcoords="offset points",
                                        fontsize=7, color=colour)
                    if nn:
                        marks.add("o")
                        ax.plot([p], [0.08], "o", mfc="none", mec=colour, ms=6,
                                transform=bottom, clip_on=False)
                ax.plot(pos, med, marker="o", ms=4, lw=1.3, ls=ls, color=colour, label=lb)
                if others:
                    ax.fill_between(pos, lo, hi, color=colour, alpha=0.12, lw=0)
            if _log_spaced(xs):  # R = 1, 0.01, 1e-4: evenly apart, not crowded at 0
                ax.set_xscale("log")
                ax.minorticks_off()
            if not _numeric(xs) or len(xs) <= 12:  # each value a tick (N = 3, 4, not 3.2)
                ax.set_xticks(pos, [_tick(x) for x in xs])
            ax.set_xlabel(key)
            ax.set_ylabel(axis_label(what, _unit(unit, plant, out)))
            ax.set_title(str(out) if per_output else "per run")
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if "x" in marks:
        handles.append(Line2D([], [], color="k", marker="x", ls="none", mew=1.8))
        labels.append("failed or diverged run(s) (k/n: k of the n runs there)")
    if "o" in marks:
        handles.append(Line2D([], [], color="k", marker="o", mfc="none", ls="none"))
        labels.append(f"run(s) without a {what} (not tracking, no step)")
    axes[0, 0].legend(handles, labels, loc="best", fontsize=7)
    how = ("\nline: the median over the other swept keys' values, band: their range"
           if len(sw.keys) > 1 else "")
    fig.suptitle(f"{title}: {what} against each swept parameter{how}", fontsize=10)
    fig.tight_layout()
    return fig


def _sweep_heatmap(sw: _Sweep, metric, what, unit, per_output, plant, names, title):
    from matplotlib.patches import Patch, Rectangle
    from matplotlib.ticker import ScalarFormatter

    ky, kx = sw.keys
    ys, xs = sw.values[ky], sw.values[kx]
    outs = sw.outputs if per_output else sw.outputs[:1]
    style = _series_style(sw, names)
    fig, axes = plt.subplots(len(sw.series), len(outs), figsize=(
        max(5.5, 0.9 * len(xs) + 3) * len(outs), max(3.2, 0.5 * len(ys) + 2) * len(sw.series)
        + 0.8), squeeze=False)
    kinds = set()
    for row, s in enumerate(sw.series):
        colour, _, lb = style[s]
        for col, out in enumerate(outs):
            ax = axes[row, col]
            z = np.full((len(ys), len(xs)), np.nan)
            state = np.zeros((len(ys), len(xs)), int)  # 0 value, 1 broken, 2 none, 3 absent
            cells: dict = {}
            for r in sw.rows.get((s, out), []):
                cells.setdefault((_hashable(r[ky]), _hashable(r[kx])), []).append(r)
            for i, y in enumerate(ys):
                for j, x in enumerate(xs):
                    got = cells.get((_hashable(y), _hashable(x)))
                    if not got:
                        state[i, j] = 3
                        continue
                    vals, nb, nn = _cell(got, metric)
                    if vals:
                        z[i, j] = float(np.median(vals))
                    else:
                        state[i, j] = 1 if nb else 2
            finite = z[np.isfinite(z)]
            lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
            if hi == lo:
                lo, hi = lo - 0.5 * (abs(lo) or 1.0), hi + 0.5 * (abs(hi) or 1.0)
            im = ax.imshow(np.ma.masked_invalid(z), cmap="viridis", vmin=lo, vmax=hi,
                           aspect="auto", origin="lower")
            cmap = im.get_cmap()
            for i in range(len(ys)):
                for j in range(len(xs)):
                    st = state[i, j]
                    kinds.add(st)
                    if st == 1:
                        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.6",
                                               hatch="xx", edgecolor="0.3", lw=0))
                    elif st == 2:
                        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.88",
                                               lw=0))
                    if st in (1, 2) or (st == 0 and len(xs) * len(ys) <= 144):
                        got = cells.get((_hashable(ys[i]), _hashable(xs[j])))
                        text = {1: _broken_word(got), 2: "no value"}.get(st,
                                                                          f"{z[i, j]:.3g}")
                        dark = st == 1 or (st == 0 and sum(cmap((z[i, j] - lo) / (hi - lo))[:3])
                                           < 1.5)
                        ax.text(j, i, text, ha="center", va="center", fontsize=7,
                                color="w" if dark else "k")
            ax.set_xticks(range(len(xs)), [_tick(x) for x in xs])
            ax.set_yticks(range(len(ys)), [_tick(y) for y in ys])
            ax.set_xlabel(kx)
            ax.set_ylabel(ky)
            fixed = [k for k in sw.keys if k in sw.free[s]]
            ax.set_title(f"{lb}" + (f", {out}" if per_output else "") + (
                f"\n(does not depend on {', '.join(fixed)})" if fixed else ""), color=colour,
                fontsize=10)
            bar = fig.colorbar(im, ax=ax)
            bar.formatter = ScalarFormatter(useOffset=False)  # 0.6000, not 1e-7 + 5.99e-1
            bar.update_ticks()
            bar.set_label(axis_label(what, _unit(unit, plant, out)))
    legend = [(1, Patch(facecolor="0.6", hatch="xx", edgecolor="0.3"), "failed or diverged"),
              (2, Patch(facecolor="0.88"), f"no {what} (not tracking, no step)"),
              (3, Patch(facecolor="w", edgecolor="0.5"), "not in the sweep")]
    shown = [(h, t) for k, h, t in legend if k in kinds]
    fig.suptitle(f"{title}: {what} over {ky} and {kx}", fontsize=10)
    if shown:
        fig.legend([h for h, _ in shown], [t for _, t in shown], loc="lower center",
                   ncol=len(shown), fontsize=8)
    fig.tight_layout(rect=(0, 0.05 if shown else 0, 1, 1))
    return fig


def _broken_word(rows) -> str:
    words = {str(r.get("status", "")).split(":", 1)[0].strip() for r in rows or []}
    return "/".join(w for w in BROKEN if w in words) or "failed"


def solvers_figure(summary, group: str = "1e-6", chosen: dict | None = None):
    """Return the figure of ``bench solvers``: solve times apart from failures, per family.

    One row per family, the closed form and the methods of accuracy ``group``, fastest
    first. Left, on a log axis, the times of the *successful* solves only: their shifted
    geometric mean (bar, ``sgm_ok_us``, the conclusions' ranking), median (dot,
    ``median_ok_us``) and 90th percentile (whisker to ``p90_ok_us``); a method with no
    successful solve has no bar, and says so. Right: the failed solves (``failed``,
    skipped ones included) out of the instances. ``chosen`` maps a family to the method
    its conclusion chooses, whose label is drawn in bold.
    """
    fams = sorted(summary.family.unique())
    rows = [summary[(summary.family == f) & summary.group.isin(["-", group])] for f in fams]
    n_max = max((len(d) for d in rows), default=1)
    fig, axes = plt.subplots(len(fams), 2, figsize=(12, 0.32 * n_max * len(fams) + 1.6),
                             squeeze=False, gridspec_kw={"width_ratios": [3, 1]})
    for (at, af), fam, d in zip(axes, fams, rows):
        d = d.assign(_t=d.sgm_ok_us.fillna(np.inf)).sort_values(["_t", "method"])
        labels = [f"{m} [{g}]" for m, g in zip(d.method, d.group)]
        y = np.arange(len(d))
        sgm = d.sgm_ok_us.to_numpy(float)
        ok = np.isfinite(sgm)
        med = d.median_ok_us.to_numpy(float)
        p90 = d.p90_ok_us.to_numpy(float)
        at.barh(y[ok], sgm[ok], color="C0", label="shifted geometric mean")
        at.errorbar(med[ok], y[ok], xerr=[np.zeros(ok.sum()), p90[ok] - med[ok]], fmt="o",
                    color="k", ms=3, elinewidth=0.8, capsize=2,
                    label="median, whisker to the 90th percentile")
        at.set_xscale("log")
        if ok.any():
            left = float(np.nanmin(np.r_[sgm[ok], med[ok]])) / 2
            at.set_xlim(left=left)
            for yi in y[~ok]:
                at.text(left * 1.1, yi, "no successful solve", va="center", fontsize=8,
                        color="C3")
        at.set_yticks(y, labels)
        af.barh(y, d.failed.to_numpy(int), color="C3")
        n = int(d.instances.max()) if len(d) else 0
        for yi, (f, k) in enumerate(zip(d.failed, d.skipped)):
            note = f"{int(f)}/{n}" + (f" ({int(k)} skipped)" if k else "")
            af.text(f + n * 0.02, yi, note, va="center", fontsize=7)
        af.set_xlim(0, max(n, 1) * 1.35)
        af.set_yticks(y, [""] * len(y))
        for a in (at, af):
            a.set_ylim(len(d) - 0.5, -0.5)  # the fastest at the top
            a.grid(alpha=0.3, axis="x")
        if chosen and chosen.get(fam):
            for tick, (m, g) in zip(at.get_yticklabels(), zip(d.method, d.group)):
                if m == chosen[fam] and g == group:
                    tick.set_fontweight("bold")
        at.set_title(f"{fam}: solve time of the successful solves (eps {group})")
        af.set_title(f"{fam}: failed solves")
        at.set_xlabel("solve time [µs]")
        af.set_xlabel(f"failed of {n} instances")
        at.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def plot_solvers(path: Path, summary, group: str = "1e-6", chosen: dict | None = None) -> None:
    """Write :func:`solvers_figure` as a PNG."""
    fig = solvers_figure(summary, group, chosen)
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    finally:
        plt.close(fig)
