"""The compute times of ``bench compare``: per controller, beside the paper's.

:func:`timing_table` sets our compute time per controller without constraints, and the
ratios to MPC-FL, beside the paper's (for ``timing.local.md``, which
:mod:`bench.studies.compare` writes); :func:`time_by_controller` sums the runs' wall time
per controller, for the summary ``bench compare`` prints.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pandas as pd

from bench import paper
from bench.studies.tables import CONTROLLERS, _ours

if TYPE_CHECKING:
    from bench.studies.compare import CaseResult


def time_by_controller(res: dict[str, CaseResult]) -> list[tuple[str, int, float]]:
    """Return ``(controller, runs, seconds)`` for the runs made now, most time first.

    The seconds are each run's wall time in its worker (the closed loop: plant and
    controller; the metrics after it take milliseconds), summed over the runs of every
    controller of that name (``lqt_fl[error]`` counts as
    ``lqt_fl``); with ``jobs`` workers the runs' share of the wall clock is about the
    total over ``jobs``.
    """
    by: dict[str, list[float]] = {}
    for r in res.values():
        for run in r.runs:
            if not run.resumed:
                by.setdefault(run.spec.controller.name, []).append(run.wall_s)
    return sorted(((c, len(w), sum(w)) for c, w in by.items()), key=lambda t: -t[2])


def timing_table(stated: pd.DataFrame, table_no: int = 3,
                 published: pd.DataFrame | None = None,
                 python: pd.DataFrame | None = None) -> pd.DataFrame:
    """Return compute time per controller without constraints, with ratios to MPC-FL.

    ``stated`` holds the unconstrained case's metrics; the paper's times come from table
    ``table_no`` (3 for the joint, 6 for the arm, where they sit on joint 1's row).
    ``python``, if given, holds the same runs on the Python engine, whose medians are set
    beside (the ``engine`` column says which engine ran ``stated``).
    """
    pub = paper.load() if published is None else published
    t = pub[(pub.table == table_no) & (pub.metric == "compute_time_s")]
    p = {r.controller: float(r.value) for r in t.itertuples()}
    first = stated.output.iloc[0]
    ours = {c: _ours(stated, c, "none", first, "compute_time_s") for c in CONTROLLERS}
    per = {c: _ours(stated, c, "none", first, "compute_per_step_us") for c in CONTROLLERS}
    eng = {c: stated[(stated.controller == c) & (stated.output == first)].engine.iloc[0]
           if "engine" in stated else "python" for c in CONTROLLERS}
    # Ratios from the medians: the totals carry every hiccup of a shared machine.
    rows = [{"controller": c, "paper [s]": p[c], "paper / MPC-FL": p[c] / p["mpc_fl"],
             "engine": eng[c], "ours, whole run [s]": ours[c],
             "ours, median per step [µs]": per[c],
             "ours / MPC-FL (medians)": per[c] / per["mpc_fl"]} for c in CONTROLLERS]
    if python is not None:
        py = {c: _ours(python, c, "none", first, "compute_per_step_us") for c in CONTROLLERS}
        for row, c in zip(rows, CONTROLLERS):
            row["Python engine, median per step [µs]"] = py[c]
            row["Python engine / MPC-FL"] = py[c] / py["mpc_fl"]
    return pd.DataFrame(rows)
