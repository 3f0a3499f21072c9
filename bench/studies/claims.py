"""The claims of the paper's text (Section 4), each checked against our runs' metrics.

:data:`CLAIMS` holds every claim with its check; :func:`claims_table` gives each one's
verdict with the stated parameters and with the variant, for ``claims.md``
(:mod:`bench.studies.compare` writes it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from bench.studies.tables import CONTROLLERS, _fmt


@dataclass(frozen=True)
class Claim:
    """A claim of the paper's text, checked against a case's metrics."""

    case: str
    text: str
    check: Callable[[pd.DataFrame], tuple[bool, str]]


def _by(df, level, metric, controllers=CONTROLLERS, agg=max):
    """Return, per controller, ``metric`` at ``level`` over the outputs (the worst joint)."""
    out = {}
    for c in controllers:
        rows = df[(df.controller == c) & (df.constraint == level)]
        vals = [float(v) for v in rows[metric]]
        out[c] = math.nan if not vals or any(math.isnan(v) for v in vals) else agg(vals)
    return out


def _argmin(df, level, metric, key=None):
    vals = _by(df, level, metric) if key is None else {c: key(df, c) for c in CONTROLLERS}
    finite = {c: v for c, v in vals.items() if not math.isnan(v)}
    best = min(finite, key=finite.get) if finite else None
    return best, ", ".join(f"{c} {_fmt(v)}" for c, v in vals.items())


def _smallest(level, metric, who, key=None):
    def check(df):
        best, ev = _argmin(df, level, metric, key)
        return best == who, f"{ev}: smallest is {best}"
    return check


def _tracking(df, level):
    """Return the controllers whose every output settles at ``level``."""
    return {c for c, v in _by(df, level, "settling_time_s").items() if not math.isnan(v)}


def _active(df, level):
    """Return the controllers whose input sat on a bound at some time, on any input."""
    return {c for c, v in _by(df, level, "u_bound_share").items() if v > 0}


def _set_is(fn, level, expected, what):
    def check(df):
        got = fn(df, level)
        return got == set(expected), f"{what}: {', '.join(sorted(got)) or 'none'}"
    return check


def _overshoot_above(level, who, band=0.012):
    def check(df):
        vals = _by(df, level, "overshoot")
        ok = all(vals[c] > band for c in who)
        return ok, ", ".join(f"{c} {_fmt(v)}" for c, v in vals.items()) + f" (band {band})"
    return check


def _overshoot_below(level, who, band=0.012):
    def check(df):
        vals = _by(df, level, "overshoot")
        ok = all(vals[c] <= band for c in who)
        return ok, ", ".join(f"{c} {_fmt(vals[c])}" for c in who) + f" (band {band})"
    return check


def _input_range(df, c):
    rows = df[(df.controller == c) & (df.constraint == "none")]
    return float((rows.u_max - rows.u_min).max()) if len(rows) else math.nan


def _slower(level, who, factor=2.0):
    def check(df):
        vals = _by(df, level, "rise_time_s")
        others = [v for c, v in vals.items() if c != who]
        ok = not math.isnan(vals[who]) and vals[who] > factor * max(others)
        return ok, ", ".join(f"{c} {_fmt(v)}" for c, v in vals.items()) + \
            f" (worst joint; {who} more than {factor:g}x the others?)"
    return check


def _less(level, metric, a, b):
    def check(df):
        vals = _by(df, level, metric)
        return vals[a] < vals[b], f"{a} {_fmt(vals[a])}, {b} {_fmt(vals[b])}"
    return check


CLAIMS = (
    Claim("A", "SDRE and LQT-FL responses have overshoots (beyond the 2 % band)",
          _overshoot_above("none", ("sdre", "lqt_fl"))),
    Claim("A", "MPC-FL and MPC-TSF give smooth responses (overshoot within the 2 % band)",
          _overshoot_below("none", ("mpc_fl", "mpc_tsf"))),
    Claim("A", "MPC-FL has the smallest settling time",
          _smallest("none", "settling_time_s", "mpc_fl")),
    Claim("A", "LQT-FL has the smallest rise time (the paper's own Table 3 gives SDRE's as "
          "smaller)", _smallest("none", "rise_time_s", "lqt_fl")),
    Claim("A", "MPC-FL has the smallest, near-zero overshoot",
          _smallest("none", "overshoot", "mpc_fl")),
    Claim("A", "MPC-TSF has the smallest input range",
          _smallest("none", "u_range", "mpc_tsf", key=_input_range)),
    Claim("A", "MPC-TSF has the smallest RMSE (the paper's own Table 3 gives SDRE's as smaller)",
          _smallest("none", "rmse", "mpc_tsf")),
    Claim("B", "at ±4.5 the constraints are active only for LQT-FL",
          _set_is(_active, "±4.5", {"lqt_fl"}, "active for")),
    Claim("B", "at ±1.9 the constraints are active for LQT-FL and SDRE",
          _set_is(_active, "±1.9", {"lqt_fl", "sdre"}, "active for")),
    Claim("B", "at ±1.9 every controller reaches the reference (settles)",
          _set_is(_tracking, "±1.9", set(CONTROLLERS), "settle")),
    Claim("B", "at ±1.8 SDRE cannot track the reference; the others can",
          _set_is(_tracking, "±1.8", {"mpc_tsf", "lqt_fl", "mpc_fl"}, "settle")),
    Claim("B", "at ±1.8 the constraints are active for LQT-FL and SDRE",
          _set_is(_active, "±1.8", {"lqt_fl", "sdre"}, "active for")),
    Claim("B", "at ±0.59 the constraints are active for all controllers",
          _set_is(_active, "±0.59", set(CONTROLLERS), "active for")),
    Claim("B", "at ±0.59 MPC-TSF settles later than MPC-FL",
          _less("±0.59", "settling_time_s", "mpc_fl", "mpc_tsf")),
    Claim("B", "at ±0.56 the constraints are active for all controllers",
          _set_is(_active, "±0.56", set(CONTROLLERS), "active for")),
    Claim("B", "at ±0.59 only LQT-FL, MPC-TSF and MPC-FL track",
          _set_is(_tracking, "±0.59", {"lqt_fl", "mpc_tsf", "mpc_fl"}, "settle")),
    Claim("B", "at ±0.56 only MPC-FL and LQT-FL track",
          _set_is(_tracking, "±0.56", {"mpc_fl", "lqt_fl"}, "settle")),
    Claim("C", "all schemes track the references (both joints settle)",
          _set_is(_tracking, "none", set(CONTROLLERS), "settle")),
    Claim("C", "the response of MPC-TSF is much slower than the others' (rise > 2x)",
          _slower("none", "mpc_tsf")),
    Claim("C", "LQT-FL's overshoot is greater than SDRE's and MPC-FL's",
          lambda df: (lambda v: (v["lqt_fl"] > max(v["sdre"], v["mpc_fl"]),
                                 ", ".join(f"{c} {_fmt(x)}" for c, x in v.items())))(
              _by(df, "none", "overshoot"))),
    Claim("C", "LQT-FL has the smallest rise time", _smallest("none", "rise_time_s", "lqt_fl")),
    Claim("C", "LQT-FL has the smallest settling time",
          _smallest("none", "settling_time_s", "lqt_fl")),
    Claim("C", "SDRE and MPC-TSF have near-zero overshoots (below 0.005 rad)",
          _overshoot_below("none", ("sdre", "mpc_tsf"), band=0.005)),
    Claim("C", "MPC-FL's overshoot is smaller than MPC-TSF's (Table 6 gives 0.0028 and 0)",
          _less("none", "overshoot", "mpc_fl", "mpc_tsf")),
    Claim("C", "MPC-FL has the smallest input range",
          _smallest("none", "u_range", "mpc_fl", key=_input_range)),
    Claim("C", "MPC-FL has the smallest RMSE", _smallest("none", "rmse", "mpc_fl")),
    Claim("D", "at ±6.1 all schemes track", _set_is(_tracking, "±6.1", set(CONTROLLERS), "settle")),
    Claim("D", "at ±6.1 the constraints are active for MPC-TSF, LQT-FL and SDRE",
          _set_is(_active, "±6.1", {"mpc_tsf", "lqt_fl", "sdre"}, "active for")),
    Claim("D", "at ±6.0 the constraints are active for all schemes",
          _set_is(_active, "±6", set(CONTROLLERS), "active for")),
    Claim("D", "at ±6.0 SDRE cannot track; the others can",
          _set_is(_tracking, "±6", {"mpc_tsf", "lqt_fl", "mpc_fl"}, "settle")),
    Claim("D", "at ±1.5/±0.3 the constraints are active for all schemes",
          _set_is(_active, "±1.5/±0.3", set(CONTROLLERS), "active for")),
    Claim("D", "at ±1.5/±0.3 SDRE and MPC-TSF cannot track; LQT-FL and MPC-FL can",
          _set_is(_tracking, "±1.5/±0.3", {"lqt_fl", "mpc_fl"}, "settle")),
    Claim("D", "at ±6.1 MPC-FL converges faster (settles first) and overshoots less than "
          "the others", lambda df: _first_and_least(df, "±6.1")),
    Claim("D", "at ±6.0 MPC-FL has less rise and settling time than the others",
          lambda df: _all_smallest(df, "±6", ("rise_time_s", "settling_time_s"))),
    Claim("D", "at ±1.5/±0.3 MPC-FL has the smallest overshoot",
          _smallest("±1.5/±0.3", "overshoot", "mpc_fl")),
    Claim("D", "over the three levels LQT-FL has the smallest rise and settling times",
          lambda df: _every_level(df, ("±6.1", "±6", "±1.5/±0.3"), "lqt_fl",
                                  ("rise_time_s", "settling_time_s"))),
    Claim("D", "over the three levels MPC-FL has the smallest RMSE",
          lambda df: _every_level(df, ("±6.1", "±6", "±1.5/±0.3"), "mpc_fl", ("rmse",))),
)


def _first_and_least(df, level):
    st, os_ = _by(df, level, "settling_time_s"), _by(df, level, "overshoot")
    fin = {c: v for c, v in st.items() if not math.isnan(v)}
    ok = bool(fin) and min(fin, key=fin.get) == "mpc_fl" and \
        all(os_["mpc_fl"] <= v for c, v in os_.items() if c != "mpc_fl")
    return ok, "settle " + ", ".join(f"{c} {_fmt(v)}" for c, v in st.items()) + \
        "; overshoot " + ", ".join(f"{c} {_fmt(v)}" for c, v in os_.items())


def _all_smallest(df, level, metrics, who="mpc_fl"):
    parts, ok = [], True
    for m in metrics:
        best, ev = _argmin(df, level, m)
        ok = ok and best == who
        parts.append(f"{m}: {ev}")
    return ok, "; ".join(parts)


def _every_level(df, levels, who, metrics):
    parts, ok = [], True
    for lv in levels:
        for m in metrics:
            best, _ = _argmin(df, lv, m)
            ok = ok and best == who
            parts.append(f"{lv} {m}: {best}")
    return ok, "; ".join(parts)


def claims_table(ours: dict[str, pd.DataFrame], variant: dict[str, pd.DataFrame],
                 variant_label: str = "g = 1") -> pd.DataFrame:
    """Return each claim's verdict with the stated parameters and with the variant.

    Only the claims whose case is in ``ours`` are checked.
    """
    rows = []
    for c in CLAIMS:
        if c.case not in ours:
            continue
        ok, ev = c.check(ours[c.case])
        row = {"case": c.case, "claim": c.text, "stated parameters": _verdict(ok),
               "evidence (stated)": ev}
        if variant:
            ok_v, ev_v = c.check(variant[c.case])
            row.update({f"variant {variant_label}": _verdict(ok_v),
                        "evidence (variant)": ev_v})
        rows.append(row)
    return pd.DataFrame(rows)


def _verdict(ok: bool) -> str:
    return "reproduced" if ok else "not reproduced"


_CLAIMS_NOTE = ("Each claim of Section 4's text, evaluated on our runs. \"Settles\" means "
                "within the 2 % band at the end of the run (every joint, for the arm); "
                "\"active\" that the applied input sat on a bound at some time; times and "
                "overshoots of the arm are those of its worse joint.")
