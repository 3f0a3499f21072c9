"""Beyond the paper: NMPC and MPC-JL beside MPC-FL (``beyond.md``, docs/beyond.md).

:func:`beyond_table` gives, per case, level, controller and output, the tracking metrics and
the time per sample of the beyond runs; :func:`beyond_timing` their times for the timing
file. :mod:`bench.studies.compare` runs the beyond configs (``BEYOND`` there names them per
study: ``beyond_*``, NMPC and MPC-JL beside MPC-FL, and ``reachable_*``, MPC-FL's
reachable target and bounds along the horizon), draws their figures and writes the files.
"""

from __future__ import annotations

import math

import pandas as pd

#: Each beyond config's levels as the paper's cases: the unconstrained one and the others.
BEYOND_CASES = {"beyond_flexjoint": {"none": "A", "other": "B"},
                "beyond_twolink": {"none": "C", "other": "D"},
                "reachable_flexjoint": {"other": "B"},
                "reachable_flexjoint_g1": {"other": "B, g = 1"},
                "reachable_twolink": {"other": "D, binding"}}


_BEYOND_NOTE = """# Beyond the paper: a true NMPC and MPC-JL beside MPC-FL

Not in the paper. `nmpc` is nonlinear MPC on the full model with the exact input bounds
(CasADi, direct multiple shooting with RK4, 2 s horizon in 40 intervals, warm-started;
IPOPT, and SQP with the qrqp QP solver as `nmpc[sqp-qrqp]`); `mpc_jl` is the paper's
Laguerre MPC on the Jacobian linearization at the reference (Section 2.1). Both have the
weights of the paper's MPC-TSF (Eqs. 45 and 51): `Q` on `chi = [x'; e]`, `R` on `u'`.
Runs are shorter than the paper's (`configs/beyond_flexjoint.toml`: 20 s,
`configs/beyond_twolink.toml`: 10 s), so their RMSE is not that of Tables 3-7. Their time
per sample is in `timing.md` (written by `nox -s speed`; each `bench compare` writes its
own to `timing.local.md`). See docs/beyond.md."""


_REACHABLE_NOTE = """## Where Case B puts MPC-FL: a reachable target and bounds along the horizon

Not in the paper (issue 17). With the stated plant no Case B level holds q1 = 0.6 rad at
rest (that takes 5.54 N m): the paper's MPC-FL swings over the top from ±4.5 to ±1.8, and
at ±0.59 and ±0.56 oscillates with a growing swing (to 1.3 rad in 100 s).
`mpc_fl[reachable]` tracks the steady-state target instead (`target = "reachable"`: the
output nearest the reference that the bounds hold at rest with 5 % of their width to
spare); `mpc_fl[reachable-points]` puts the target on the bound (`target_margin = 0`) and
imposes the bounds at 3 points of the horizon too (`constraint_points = 3`, 0.5 s apart);
`mpc_fl[points]` has the points without a target (g = 1 only: with the stated plant the
plan still aims at 0.6 rad, the points' rows contradict at most samples and it swings as
the paper's, docs/controllers.md). `nmpc[sqp-qrqp]` is beyond_flexjoint's
NMPC (the same runs as its IPOPT). Case B's 100 s and five levels, with the stated plant
(`configs/reachable_flexjoint.toml`) and the g = 1 variant, where every level but ±0.56
holds the reference (`reachable_flexjoint_g1.toml`); the arm, with the points only, at
levels where MPC-FL's coupled rows bind (`reachable_twolink.toml`, 10 s; the arm holds any
reference at rest, so its target is the reference). The time per sample is in the
`timing.local.md` each `bench compare` writes. See docs/beyond.md."""


def _have_casadi() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def beyond_table(metrics: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Return, per case, level, controller and output, tracking metrics and time per sample.

    The time columns (``median [µs]``, ``p90 [µs]``, ``x MPC-FL``: the ratio of medians at
    the same case and level) are :data:`BEYOND_TIMES`; ``beyond.md`` leaves them to the
    timing file.
    """
    rows = []
    for name, df in metrics.items():
        cases = BEYOND_CASES.get(name, {})
        for (level, output), d in df.groupby(["constraint", "output"], sort=False):
            ref = d[d.controller == "mpc_fl"].compute_per_step_us
            ref = float(ref.iloc[0]) if len(ref) else math.nan
            for r in d.itertuples():
                rows.append({
                    "case": cases.get("none" if level == "none" else "other", name),
                    "constraint": level, "controller": r.controller, "output": output,
                    "rise [s]": r.rise_time_s, "settle [s]": r.settling_time_s,
                    "overshoot": r.overshoot, "u min": r.u_min, "u max": r.u_max,
                    "RMSE": r.rmse, "y end": r.y_final,
                    "median [µs]": r.compute_per_step_us, "p90 [µs]": r.compute_p90_us,
                    "x MPC-FL": r.compute_per_step_us / ref,
                    "failures": str(int(r.qp_failures)), "status": r.status})
    return pd.DataFrame(rows)


#: The columns of :func:`beyond_table` that are times, which vary from run to run.
BEYOND_TIMES = ("median [µs]", "p90 [µs]", "x MPC-FL")


def beyond_timing(bt: pd.DataFrame) -> pd.DataFrame:
    """Return the time per sample of the runs beyond the paper, per case, level, controller.

    ``bt`` is :func:`beyond_table`; a controller's step is timed once per run, so the
    first output's row of each run is kept.
    """
    first = bt.groupby(["case", "constraint", "controller"], sort=False).head(1)
    t = first[["case", "constraint", "controller", *BEYOND_TIMES]].copy()
    for c in BEYOND_TIMES:
        t[c] = [f"{v:.1f}" for v in t[c]]
    return t.reset_index(drop=True)
