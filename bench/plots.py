"""Figures like the paper's (Figures 3-8): outputs and inputs against time.

The only module that imports pyplot; it uses the non-interactive Agg back end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.results import atomic_write  # noqa: E402


@dataclass(frozen=True)
class Curves:
    """What :func:`plot_level` draws of a run: sample times, outputs and applied inputs."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray


def plot_level_task(args: tuple) -> None:
    """:func:`plot_level` on one tuple of arguments, for ``ProcessPoolExecutor.map``."""
    plot_level(*args)


def plot_level(path: Path, runs: list, plant, bounds, reference, title: str) -> None:
    """Write a PNG with, per output, the output and its input for every controller.

    Parameters
    ----------
    path
        Destination PNG.
    runs
        ``(label, trajectory)`` pairs, all at the same constraint level; a trajectory is a
        :class:`~bench.simulate.Trajectory` or :class:`Curves` (``t``, ``y``, ``u``).
    plant
        The plant (for names and sizes).
    bounds
        The constraint level (drawn as dashed lines).
    reference
        Output reference (drawn dashed).
    title
        Figure title.
    """
    n_y = plant.n_y
    t_end = max(float(tr.t[-1]) for _, tr in runs)
    span = _interesting_span(runs, reference, t_end)
    fig, axes = plt.subplots(2, n_y, figsize=(7.5 * n_y, 6.5), squeeze=False, sharex=True)
    for i in range(n_y):
        ay, au = axes[0, i], axes[1, i]
        for label, tr in runs:
            k = min(len(tr.t), int(np.searchsorted(tr.t, span, side="right")) + 1)  # shown part
            ay.plot(tr.t[:k], tr.y[:k, i], label=label, lw=1.2)
            if len(tr.u):
                au.step(tr.t[:k - 1], tr.u[:k - 1, i], where="post", label=label, lw=1.0)
        ay.axhline(reference[i], color="k", ls="--", lw=0.8, label="reference")
        j = min(i, plant.n_u - 1)
        shown = [tr.u[:, j] for _, tr in runs if len(tr.u)]
        for b in _drawn_bounds((bounds.u_min[j], bounds.u_max[j]),
                               np.concatenate(shown) if shown else np.empty(0)):
            au.axhline(b, color="r", ls="--", lw=0.8)
        ay.set_ylabel(f"{plant.output_names[i]} [rad]")
        au.set_ylabel(f"{plant.input_names[j]} [N m]")
        au.set_xlabel("time [s]")
        ay.grid(alpha=0.3)
        au.grid(alpha=0.3)
        ay.legend(loc="best", fontsize=8)
    axes[0, 0].set_xlim(0, span)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    finally:
        plt.close(fig)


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
