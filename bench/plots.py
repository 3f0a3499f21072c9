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


def plot_solvers(path: Path, summary) -> None:
    """Write a bar chart of the shifted geometric mean per method, one panel per family."""
    fams = sorted(summary.family.unique())
    fig, axes = plt.subplots(1, len(fams), figsize=(6 * len(fams), 7), squeeze=False)
    for ax, fam in zip(axes[0], fams):
        d = summary[(summary.family == fam) & (summary.group.isin(["-", "1e-6"]))]
        d = d.sort_values("sgm_us")
        ax.barh([f"{m} [{g}]" for m, g in zip(d.method, d.group)], d.sgm_us, color="C0")
        ax.set_xscale("log")
        ax.set_xlabel("shifted geometric mean of solve time [µs] (eps 1e-6)")
        ax.set_title(fam)
        ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    finally:
        plt.close(fig)
