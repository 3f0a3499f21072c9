"""``bench compare``: the paper's studies regenerated beside the paper's values.

It runs (or reuses up-to-date results of) the paper's cases, each with the paper's
stated parameters and with a clearly named variant (the joint with ``g = 1``, the
arm with the textbook Coriolis vector; see the audit), and writes under
``results/paper/``:

* ``table3``, ``table4`` (the joint) and ``table6``, ``table7`` (the arm), as CSV and
  Markdown: for every controller, constraint level, output and metric, the paper's
  value, ours, and the difference, with a mark where one side is N/A and the other
  is not;
* ``claims.md``: each claim of the paper's text, reproduced or not, with the numbers;
* ``audit.md``: the physical consistency audit;
* ``timing.local.md``: this run's compute time per controller, and the ratios beside the
  paper's (and the time per sample of the runs beyond the paper). Times change from run to
  run, so this file is not committed (``.gitignore``): the committed ``timing.md`` is
  written by ``nox -s speed``, from the same tables of a run of its own;
* ``lqt_forms.md``: the three LQT-FL tracking forms against the paper's LQT-FL;
* ``fig3.png`` ... ``fig8.png``, ``fig10.png`` ... ``fig13.png``: the counterparts of
  the paper's figures.

Everything but ``timing.local.md`` is deterministic, so that a test can check that the
committed files are what the code produces now, and a fresh clone stays clean after its
first ``bench compare``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench import paper
from bench.config import ExperimentConfig, load
from bench.experiments import (
    RunResult,
    _curves,
    _load_run,
    most_serious,
    plan_runs,
    run_sweeps,
    status_summary,
    status_word,
)

CONTROLLERS = ("sdre", "mpc_tsf", "lqt_fl", "mpc_fl")  # the paper's row order
LQT_FORMS = ("error", "integral", "augmented")
TABLE_METRICS = ("rise_time_s", "settling_time_s", "overshoot", "u_min", "u_max", "rmse")


@dataclass(frozen=True)
class Study:
    """One of the paper's two examples: its cases, tables, figures and variant."""

    title: str
    stated: dict  # case letter -> config stem, with the paper's stated parameters
    variant: dict  # case letter -> config stem of the variant
    variant_label: str
    variant_suffix: str
    tables: dict  # case letter -> table number
    figures: dict  # (case letter, level label) -> figure number


#: The paper's flexible-joint cases (Section 4.1) and two-link-arm cases (Section 4.2).
JOINT = Study("flexible joint", {"A": "flexjoint_caseA", "B": "flexjoint_caseB"},
              {"A": "flexjoint_caseA_variant_g1", "B": "flexjoint_caseB_variant_g1"},
              "g = 1", "_variant_g1", {"A": 3, "B": 4},
              {("A", "none"): 3, ("B", "±4.5"): 4, ("B", "±1.9"): 5, ("B", "±1.8"): 6,
               ("B", "±0.59"): 7, ("B", "±0.56"): 8})
ARM = Study("two-link arm", {"C": "twolink_caseC", "D": "twolink_caseD"},
            {"C": "twolink_caseC_variant_textbook", "D": "twolink_caseD_variant_textbook"},
            "textbook Coriolis", "_variant_textbook", {"C": 6, "D": 7},
            {("C", "none"): 10, ("D", "±6.1"): 11, ("D", "±6"): 12, ("D", "±1.5/±0.3"): 13})
STUDIES = (JOINT, ARM)
#: Beyond the paper: NMPC and MPC-JL beside MPC-FL, per study (docs/beyond.md).
BEYOND = {JOINT.title: "beyond_flexjoint", ARM.title: "beyond_twolink"}
BEYOND_CASES = {"beyond_flexjoint": {"none": "A", "other": "B"},
                "beyond_twolink": {"none": "C", "other": "D"}}


#: The file of this run's compute times: not committed (see the module's docstring).
TIMING = "timing.local.md"
#: Its second paragraph, which ``nox -s speed`` replaces when it writes the committed
#: ``timing.md`` from it.
TIMING_SOURCE = ("Measured by this run of `bench compare`; not committed (the committed "
                 "`timing.md` is written by `nox -s speed`).")
#: Seconds of each unconstrained case run again on the Python engine for the timing: its
#: per-step medians, not whole runs (interpreted, a whole Case A run of SDRE took 77 s).
PYTHON_TIMING_S = 20.0
#: The name those timing configs get after their case's (``flexjoint_caseA_python_engine``).
PYTHON_TIMING = "_python_engine"


# --- running ------------------------------------------------------------------------------
def _lqt_form_configs(cfg: ExperimentConfig) -> ExperimentConfig:
    """Return ``cfg`` with only LQT-FL, once per other tracking form, named ``lqt_fl[form]``.

    The config's own ``lqt_fl`` is the run of its own form: that one is not run again.
    """
    base = next(c for c in cfg.controllers if c.name == "lqt_fl")
    forms = [f for f in LQT_FORMS if f != base.params.form]
    ctrls = tuple(dataclasses.replace(base, label=f"lqt_fl[{f}]",
                                      params=dataclasses.replace(base.params, form=f))
                  for f in forms)
    raw = dict(cfg.raw, lqt_forms=forms)
    return dataclasses.replace(cfg, name=f"{cfg.name}_lqt_forms", controllers=ctrls, raw=raw)


@dataclass
class CaseResult:
    """The metrics of one config and all its runs, in plan order.

    A run reused from the cache (``resumed``) has no trajectory: its curves are saved in
    ``folder``. ``reused`` counts the runs reused; :attr:`ran_now` says whether any ran.
    """

    cfg: ExperimentConfig
    metrics: pd.DataFrame
    runs: list[RunResult]
    reused: int = 0
    folder: Path | None = None

    @property
    def ran_now(self) -> bool:
        """Whether any of its runs ran in this process (else all were reused)."""
        return any(not r.resumed for r in self.runs)


def run_cases(cfgs: dict[str, ExperimentConfig], cache: Path, jobs: int = 2,
              reuse: bool = True,
              progress: Callable[[int, int], None] | None = None) -> dict[str, CaseResult]:
    """Run every config through the sweep runner, reusing the saved runs that are current.

    One :func:`bench.experiments.run_sweeps` call for all cases (one pool, the costliest
    runs first): each run is saved as it finishes, as ``bench run`` saves it,
    ``cache/<name>/runs/<run key>.json``, with the curves its figure needs. A saved run is
    reused only if it was made by this code (:func:`bench.kernels.base.code_key`) with
    the same ``experiment.engine`` setting; a run without such a record (missing, damaged,
    older code) is run again. ``progress(done, total)`` counts the runs that ran.
    """
    from bench.kernels.base import code_key
    from bench.results import metrics_frame

    names = list(cfgs)
    total = [0]
    done = [0]

    def finished(spec, res):
        done[0] += 1
        if progress is not None:
            progress(done[0], total[0])

    work = [(cfgs[n], cache / n) for n in names]
    if progress is not None:  # what is left to run, for the bar's total
        code = code_key()
        for cfg, folder in work:
            plant = cfg.make_plant()
            total[0] += sum(not reuse or _load_run(folder, c, spec, plant, True, code=code)
                            is None for c, spec in plan_runs(cfg))
    got = run_sweeps(work, jobs, resume=reuse, overwrite=True, progress=finished,
                     curves=True, code=code_key(), outputs=False)
    out: dict[str, CaseResult] = {}
    for name, (runs, _) in zip(names, got):
        reused = sum(r.resumed for r in runs)
        df = metrics_frame([row for r in runs for row in r.rows])
        out[name] = CaseResult(cfgs[name], df, runs, reused, cache / name)
    return out


def status_counts(res: dict[str, CaseResult]) -> str:
    """Return how many runs of every config have each status word: ``3 not tracking, 9 ok``.

    The Python engine's timing runs are left out: they are the first seconds of runs
    counted already, and a status of a run cut short says nothing.
    """
    return status_summary(st for name, r in res.items() if not name.endswith(PYTHON_TIMING)
                          for st in _run_statuses(r.metrics).values())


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


# --- tables -------------------------------------------------------------------------------
def _ours(df: pd.DataFrame, controller: str, constraint: str, output: str, metric: str) -> float:
    row = df[(df.controller == controller) & (df.constraint == constraint) & (df.output == output)]
    return float(row.iloc[0][metric]) if len(row) else math.nan


def _mark(paper_value: str, ours: float) -> str:
    if paper_value == paper.NA:
        return "both N/A" if math.isnan(ours) else "paper N/A, ours a value"
    return "ours N/A (does not exist)" if math.isnan(ours) else ""


def comparison_table(table_no: int, stated: pd.DataFrame, variant: pd.DataFrame | None,
                     published: pd.DataFrame | None = None,
                     u_rest: float | None = None) -> pd.DataFrame:
    """Return the paper's table ``table_no`` beside our values, cell by cell.

    Columns: ``constraint, controller, output, metric, paper, ours, diff, mark`` and,
    with a variant, ``ours_variant, diff_variant, mark_variant``. ``diff`` is ours minus
    the paper's; compute time is left to :func:`timing_table`. With ``u_rest``, the
    input that holds the reference at rest with the stated parameters, a ``physics``
    column flags the published cells that cannot come from the stated model: a largest
    input below ``u_rest``, or a settling time at a level below ``u_rest``.
    """
    pub = paper.load() if published is None else published
    pub = pub[(pub.table == table_no) & (pub.metric.isin(TABLE_METRICS))]
    rows = []
    for r in pub.itertuples(index=False):
        p = paper.as_number(r.value)
        row = {"constraint": r.constraint, "controller": r.controller, "output": r.output,
               "metric": r.metric, "paper": r.value}
        for suffix, df in (("", stated), ("_variant", variant)):
            if df is None:
                continue
            o = _ours(df, r.controller, r.constraint, r.output, r.metric)
            row[f"ours{suffix}"] = o
            row[f"diff{suffix}"] = o - p if not (math.isnan(o) or math.isnan(p)) else math.nan
            row[f"mark{suffix}"] = _mark(r.value, o)
        if u_rest is not None:
            row["physics"] = _physics(r, p, u_rest)
        rows.append(row)
    return pd.DataFrame(rows)


def _run_statuses(df: pd.DataFrame) -> dict[tuple[str, str], str]:
    """Return, per ``(controller, constraint)``, the run's most serious status over its outputs."""
    out: dict[tuple[str, str], str] = {}
    for r in df.itertuples(index=False):
        key, st = (r.controller, r.constraint), str(r.status)
        out[key] = most_serious([out[key], st]) if key in out else st
    return out


def with_status(table: pd.DataFrame, stated: pd.DataFrame, variant: pd.DataFrame | None
                ) -> tuple[pd.DataFrame, str]:
    """Return a comparison table with the status of each run that is not ``ok``, and its notes.

    Columns ``status`` (and ``status_variant``) hold the first word(s) of the run's status
    (``not tracking``, ``degraded``, ...) where it is not ``ok``; the notes list, per full
    status, the runs that have it. For the Markdown tables (the CSV files keep their columns).
    """
    t = table.copy()
    notes = []
    for suffix, df in (("", stated), ("_variant", variant)):
        if df is None:
            continue
        st = _run_statuses(df)
        words = [status_word(st.get((r.controller, r.constraint), "ok"))
                 for r in t.itertuples(index=False)]
        t[f"status{suffix}"] = ["" if w == "ok" else w for w in words]
        by: dict[str, list[str]] = {}
        for (c, level), full in st.items():
            if status_word(full) != "ok":
                by.setdefault(full, []).append(f"{c} {level}")
        which = " (variant)" if suffix else ""
        notes += [f"- {', '.join(runs)}{which}: `{full}`" for full, runs in by.items()]
    return t, ("Runs whose status is not `ok`:\n\n" + "\n".join(notes) + "\n") if notes else ""


def _physics(r, value: float, u_rest: float) -> str:
    """Say why a published cell cannot come from the stated parameters, if it cannot."""
    if r.metric == "u_max" and not math.isnan(value) and value < u_rest:
        return f"impossible: holding the reference needs {u_rest:.3f} N m"
    if r.metric == "settling_time_s" and not math.isnan(value) and r.constraint != "none":
        level = float(r.constraint.lstrip("±").split("/")[0])
        if level < u_rest:
            return f"impossible: ±{level:g} cannot hold the reference ({u_rest:.3f} N m needed)"
    return ""


def _fmt(v, digits: int = 4) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{v:.{digits}f}"


def markdown(df: pd.DataFrame, digits: int = 4) -> str:
    """Return a frame as a GitHub Markdown table."""
    head = "| " + " | ".join(df.columns) + " |"
    sep = "| " + " | ".join("---" for _ in df.columns) + " |"
    body = ["| " + " | ".join(_fmt(v, digits) for v in row) + " |"
            for row in df.itertuples(index=False)]
    return "\n".join([head, sep, *body]) + "\n"


# --- claims -------------------------------------------------------------------------------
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


# --- physical consistency audit -----------------------------------------------------------
def audit_table(cfgs: dict[str, ExperimentConfig], published: pd.DataFrame | None = None
                ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Set the input each case needs at rest against the paper's input ranges and levels.

    For every case and level: the input that holds the reference at rest, whether the
    level allows it, the highest output any controller could hold within the level,
    and the largest input the paper reports (Table 3) set against the rest input.
    """
    pub = paper.load() if published is None else published
    t3 = pub[(pub.table == 3)]
    paper_umax = {r.controller: float(r.value) for r in t3.itertuples() if r.metric == "u_max"}
    rows = []
    for name, cfg in cfgs.items():
        plant = cfg.make_plant()
        _, u_e = plant.equilibrium(cfg.reference)
        u_rest = float(u_e[0])
        for b in cfg.levels:
            a = b.u_max[0]
            if math.isfinite(a):
                # the link hangs at asin(a / (M g L)) at most: u = M g L sin(q1) at rest
                mgl = u_rest / math.sin(cfg.reference[0])
                hold = math.asin(min(1.0, a / mgl))
                can = a >= u_rest
            else:
                hold, can = cfg.reference[0], True
            rows.append({"config": name, "g": plant.params.g, "level": b.label,
                         "rest input for 0.6 rad [N m]": u_rest,
                         "level can hold 0.6 rad": "yes" if can else "no",
                         "highest angle held at rest [rad]": hold})
    df = pd.DataFrame(rows)
    paper_rows = pd.DataFrame([{"controller": c, "paper's largest input (Table 3) [N m]": v}
                               for c, v in paper_umax.items()])
    return df, paper_rows


# --- timing -------------------------------------------------------------------------------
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


# --- figures ------------------------------------------------------------------------------
def _level_task(path: Path, cr: CaseResult, bounds, title: str) -> tuple:
    """Return the :func:`bench.plots.plot_level` arguments for one level of a case.

    Only the curves a figure draws (``t``, ``y``, ``u``) are kept, so that the task is
    cheap to send to another process; a reused run's are read from the case's folder.
    """
    from bench.plots import Curves

    plant = cr.cfg.make_plant()
    curves = [(r.spec.controller.label, _curves(r, cr.folder, plant))
              for r in cr.runs if r.spec.bounds == bounds]
    runs = [(label, Curves(c.t, c.y, c.u)) for label, c in curves if c is not None]
    names = {c.label: c.name for c in cr.cfg.controllers}  # each controller's colour
    return (path, runs, plant, bounds, cr.cfg.reference, title, names)


def _what(label: str, plant) -> str:
    """Return a figure title's words for a constraint level, in the plant's input unit."""
    from bench.plants.base import units

    unit = set(units(plant, "input"))
    unit = f" {unit.pop()}" if len(unit) == 1 and "" not in unit else ""
    return "no input constraints" if label == "none" else f"input constraints {label}{unit}"


def figure_tasks(out: Path, case_results: dict[str, CaseResult], study: Study,
                 variant: bool = False) -> list[tuple]:
    """Return the figure tasks (see :func:`_level_task`) of the study's figures."""
    names = study.variant if variant else study.stated
    suffix = study.variant_suffix if variant else ""
    tasks = []
    for (case, level), num in study.figures.items():
        cr = case_results[names[case]]
        path = out / f"fig{num}{suffix}.png"
        if not cr.ran_now and path.exists():  # nothing new to draw
            continue
        bounds = next(r.spec.bounds for r in cr.runs if r.spec.bounds.label == level)
        title = (f"Figure {num}: {study.title}, {_what(level, cr.cfg.make_plant())}"
                 f"{f' (variant: {study.variant_label})' if variant else ''}")
        tasks.append(_level_task(path, cr, bounds, title))
    return tasks


def write_figures(tasks: list[tuple], jobs: int = 1) -> list[Path]:
    """Render figure tasks (see :func:`figure_tasks`), in ``jobs`` processes when > 1."""
    from bench import plots

    if jobs > 1 and len(tasks) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
            list(pool.map(plots.plot_level_task, tasks))
    else:
        for task in tasks:
            plots.plot_level(*task)
    return [task[0] for task in tasks]


# --- beyond the paper ---------------------------------------------------------------------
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


def beyond_figure_tasks(out: Path, case_results: dict[str, CaseResult]) -> list[tuple]:
    """Return figure tasks (``beyond_<config>__<level>.png``) for the beyond runs."""
    return [_level_task(out / f"{name}__{b.slug}.png", cr, b,
                        f"Beyond the paper: {cr.cfg.plant}, {_what(b.label, cr.cfg.make_plant())}")
            for name, cr in case_results.items() for b in cr.cfg.levels
            if cr.ran_now or not (out / f"{name}__{b.slug}.png").exists()]


# --- the arm's audit ----------------------------------------------------------------------
def momentum_audit(stated_c: pd.DataFrame, published: pd.DataFrame | None = None
                   ) -> pd.DataFrame:
    """Check the paper's Case C torques on joint 1 against the momentum of a rest-to-rest move.

    Without gravity ``theta1`` is a cyclic coordinate: with the Coriolis vector of this mass
    matrix, ``d/dt (M11 th1' + M12 th2') = u1`` exactly, so a move from rest to rest needs
    ``int u1 dt = 0``: ``u1`` must change sign (or stay zero). A published range of ``u1``
    that stays on one side of zero with a nonzero peak cannot come from such a move. (With
    the printed vector the momentum changes by ``int h (th1'^2 - th2'^2) dt`` besides, a
    small term at the rates of a slow move.)
    """
    pub = paper.load() if published is None else published
    t6 = pub[(pub.table == 6) & (pub.output == "theta1")]
    rows = []
    for c in CONTROLLERS:
        lo = float(t6[(t6.controller == c) & (t6.metric == "u_min")].value.iloc[0])
        hi = float(t6[(t6.controller == c) & (t6.metric == "u_max")].value.iloc[0])
        ours_lo = _ours(stated_c, c, "none", "theta1", "u_min")
        ours_hi = _ours(stated_c, c, "none", "theta1", "u_max")
        one_sided = (lo >= 0 and hi > 0) or (hi <= 0 and lo < 0)
        rows.append({"controller": c, "paper u1 range [N m]": f"({lo:.4f}, {hi:.4f})",
                     "ours [N m]": f"({ours_lo:.4f}, {ours_hi:.4f})",
                     "paper's range possible from rest to rest": "no" if one_sided else "yes"})
    return pd.DataFrame(rows)


def energy_audit(cfg: ExperimentConfig, seconds: float = 10.0) -> pd.DataFrame:
    """Kinetic energy of the arm coasting with ``u = 0``, printed and textbook Coriolis.

    The textbook vector conserves ``0.5 theta'^T M theta'``; Eq. (48) as printed does not.
    """
    import dataclasses as dc

    from bench.integrate import rk4

    rows = []
    for cor in ("printed", "textbook"):
        plant = type(cfg.make_plant())(dc.replace(cfg.plant_params, coriolis=cor))
        x = [0.0, 0.5, 1.0, -1.0]
        e0 = plant.kinetic_energy(x)
        lo = hi = e0
        for k in range(int(seconds / 0.001)):
            x = rk4(lambda t, xx: plant.dynamics(t, xx, (0.0, 0.0)), k * 0.001, x, 0.001, 1)
            e = plant.kinetic_energy(x)
            lo, hi = min(lo, e), max(hi, e)
        rows.append({"Coriolis vector": cor, "start": "theta = (0, 0.5), rates (1, -1)",
                     "kinetic energy at 0 [J]": e0, "least [J]": lo, "greatest [J]": hi,
                     "swing relative to start": (hi - lo) / e0})
    return pd.DataFrame(rows)


# --- everything ---------------------------------------------------------------------------
def compare(config_dir: Path, out: Path, jobs: int = 2, reuse: bool = True,
            progress: Callable[[int, int], None] | None = None, variant: bool = True,
            studies: tuple[Study, ...] = STUDIES, beyond: bool = True, engine: str = "auto",
            python_timing: bool = True) -> tuple[dict[str, Path], dict[str, CaseResult]]:
    """Run the paper's studies and write every table, claim, audit and figure.

    With ``variant=False`` only the paper's stated parameters are run, and the tables have
    no variant columns. With ``beyond`` (and CasADi installed) the controllers beyond the
    paper run too and ``beyond.md`` is written. ``engine`` runs every config on that engine
    (:mod:`bench.engine`); with ``python_timing`` (and another engine) the unconstrained
    cases run once more on the Python engine, for :data:`TIMING`. Returns the files written,
    by name, and the results of every config.
    """
    from bench.errors import ConfigError
    from bench.experiments import check
    from bench.results import atomic_write, check_destination

    def names(study):
        return [*study.stated.values(), *(study.variant.values() if variant else ())]

    check_destination(out, "--out")
    if not Path(config_dir).is_dir():
        raise ConfigError("--configs", "", "an existing folder with the paper's configs",
                          str(config_dir))

    # compare keeps metrics and figures, not time series
    cfgs = {n: dataclasses.replace(load(config_dir / f"{n}.toml"), timeseries=False,
                                   engine=engine)
            for st in studies for n in names(st)}
    forms = {}
    if JOINT in studies:
        for g in (JOINT.stated, JOINT.variant) if variant else (JOINT.stated,):
            forms[f"{g['A']}_lqt_forms"] = _lqt_form_configs(cfgs[g["A"]])
    extra = {}
    if beyond and _have_casadi():
        extra = {BEYOND[st.title]: dataclasses.replace(
            load(config_dir / f"{BEYOND[st.title]}.toml"), timeseries=False, engine=engine)
            for st in studies}
    # the unconstrained cases once more on the Python engine, for the timing: the first
    # PYTHON_TIMING_S of each (interpreted, SDRE's and MPC-TSF's steps take milliseconds)
    python = {} if engine == "python" or not python_timing else {
        f"{n}{PYTHON_TIMING}": dataclasses.replace(
            cfgs[n], name=f"{n}{PYTHON_TIMING}", engine="python",
            t_final=min(cfgs[n].t_final, PYTHON_TIMING_S))
        for st in studies for (c, lv) in st.figures if lv == "none"
        for n in (st.stated[c],)}
    for cfg in (*cfgs.values(), *extra.values()):
        check(cfg, out)  # every controller builds on its plant, before any run
    res = run_cases({**cfgs, **forms, **extra, **python}, out / "runs", jobs, reuse, progress)
    written: dict[str, Path] = {}

    def put(name: str, text: str) -> None:
        path = out / name
        atomic_write(path, lambda p: p.write_text(text))
        written[name] = path

    claims_md, timing_md, audit_md, fig_tasks = [], [], [], []
    for st in studies:
        stated = {k: res[n].metrics for k, n in st.stated.items()}
        var = {k: res[n].metrics for k, n in st.variant.items()} if variant else {}
        first = cfgs[next(iter(st.stated.values()))]
        plant = first.make_plant()
        u_rest = float(np.max(np.abs(plant.equilibrium(first.reference)[1])))
        for case, tno in st.tables.items():
            df = comparison_table(tno, stated[case], var.get(case), u_rest=u_rest)
            note = _TABLE_NOTE.format(variant=st.variant_label) + (
                _JOINT_PHYSICS if st is JOINT else _ARM_PHYSICS)
            put(f"table{tno}.csv", df.to_csv(index=False, float_format="%.4f"))
            md, notes = with_status(df, stated[case], var.get(case))
            put(f"table{tno}.md", f"# Table {tno}, regenerated ({st.title})\n\n{note}\n\n"
                + markdown(md) + (f"\n{notes}" if notes else ""))
        claims_md.append(f"## {st.title}\n\n" + markdown(claims_table(stated, var,
                                                                         st.variant_label)))
        unconstrained = next(c for c, lv in st.figures if lv == "none")
        py = res.get(f"{st.stated[unconstrained]}{PYTHON_TIMING}")
        timing_md.append(f"## {st.title}, without constraints (Table "
                         f"{st.tables[unconstrained]})\n\n"
                         + markdown(timing_table(stated[unconstrained],
                                                 st.tables[unconstrained],
                                                 python=py.metrics if py else None), 2))
        fig_tasks += figure_tasks(out, res, st)
        if variant:
            fig_tasks += figure_tasks(out, res, st, variant=True)
    if extra:
        fig_tasks += beyond_figure_tasks(out, {n: res[n] for n in extra})
        bt = beyond_table({n: res[n].metrics for n in extra})
        timing_md.append("## Beyond the paper (beyond.md's runs)\n\nMedian and 90th "
                         "percentile time per sample; `x MPC-FL` is the ratio of medians at "
                         "the same case and level.\n\n" + markdown(beyond_timing(bt)))
        put("beyond.md", _BEYOND_NOTE + "\n\n"
            + markdown(bt.drop(columns=list(BEYOND_TIMES)), 4) + "\n")
    for p in write_figures(fig_tasks, jobs):
        written[p.name] = p
    if JOINT in studies:
        a, pr = audit_table({g["B"]: cfgs[g["B"]] for g in
                             ((JOINT.stated, JOINT.variant) if variant else (JOINT.stated,))})
        audit_md.append("## flexible joint\n\n" + _AUDIT_NOTE + "\n\n" + markdown(a) + "\n"
                        + markdown(pr))
        forms_df = _lqt_forms_table(res)
        put("lqt_forms.md", "# LQT-FL: which tracking form resembles the paper?\n\n"
            "Case A, each form of `lqt_fl` (see `bench/controllers/lqt_fl.py`) beside the "
            "paper's LQT-FL row of Table 3.\n\n" + markdown(forms_df))
    if ARM in studies:
        audit_md.append("## two-link arm\n\n" + _ARM_AUDIT_NOTE + "\n\n"
                        + markdown(energy_audit(cfgs[ARM.stated["C"]])) + "\n"
                        + _MOMENTUM_NOTE + "\n\n"
                        + markdown(momentum_audit(res[ARM.stated["C"]].metrics)))
    put("claims.md", "# The paper's claims, checked\n\n" + _CLAIMS_NOTE + "\n\n"
        + "\n".join(claims_md))
    put("audit.md", "# Physical consistency audit\n\n" + "\n".join(audit_md))
    put(TIMING, "# Compute time\n\n" + TIMING_SOURCE + "\n\nIt varies "
        "from run to run (the machine is shared), the ratios less so. The step is timed "
        "around the controller's step alone, on the engine named (see docs/engines.md, \"Speed\"); "
        f"the Python engine's columns are the same runs' first {PYTHON_TIMING_S:g} s on the "
        "Python engine (the kernels interpreted), in the same session.\n\n"
        + "\n".join(timing_md))
    return written, res


def _lqt_forms_table(res: dict[str, CaseResult]) -> pd.DataFrame:
    pub = paper.load()
    lq = pub[(pub.table == 3) & (pub.controller == "lqt_fl")]
    rows = [{"form": "paper (Table 3)", **{m: paper.as_number(v) for m, v in
                                           zip(lq.metric, lq.value) if m in TABLE_METRICS}}]
    for suffix, name in (("", JOINT.stated["A"]), (" (variant g = 1)", JOINT.variant["A"])):
        if f"{name}_lqt_forms" not in res:
            continue
        df = pd.concat([res[f"{name}_lqt_forms"].metrics, res[name].metrics])
        own = next(c for c in res[name].cfg.controllers if c.name == "lqt_fl")
        for f in LQT_FORMS:
            label = own.label if f == own.params.form else f"lqt_fl[{f}]"
            r = df[df.controller == label].iloc[0]
            rows.append({"form": f + suffix, **{m: float(r[m]) for m in TABLE_METRICS}})
    return pd.DataFrame(rows, columns=["form", *TABLE_METRICS])


_TABLE_NOTE = ("`paper` is the published value (N/A: \"values much greater than the others or "
               "non-existent\"); `ours` is with the paper's stated parameters, "
               "`ours_variant` with the variant ({variant}); `diff` is ours minus the paper's; "
               "`mark` flags a cell where one side is N/A and the other is not. Our missing "
               "values (—) do not exist: the output never reached 90 % or never settled in "
               "the 2 % band. `status` (`status_variant`) is our run's status where it is not "
               "`ok` (`not tracking`, `degraded`, ...; README \"What a run writes\"), the full "
               "statuses listed below the table. ")
_JOINT_PHYSICS = ("`physics` flags published values that cannot come from the stated "
                  "parameters: with Table 2, holding q1 = 0.6 rad at rest takes "
                  "M g L sin(0.6) = 5.539 N m, so no input range that stays below it and no "
                  "level below it can end at the reference (see audit.md).")
_ARM_PHYSICS = ("Without gravity the arm needs no input at rest, so every level can hold "
                "the references and the `physics` column stays empty; but see audit.md for "
                "the paper's MPC-TSF torque on joint 1, which cannot come from a move from rest "
                "to rest.")
_MOMENTUM_NOTE = ("Without gravity theta1 is cyclic: with the Coriolis vector of this mass "
                  "matrix d/dt (M11 theta1' + M12 theta2') = u1, so a move from rest to rest "
                  "needs the integral of u1 to vanish, and u1 must change sign. A published "
                  "u1 range on one side of zero with a nonzero peak cannot come from one "
                  "(with the printed vector the momentum also changes by the integral of "
                  "h (theta1'^2 - theta2'^2), small at the rates of a slow move).")
_CLAIMS_NOTE = ("Each claim of Section 4's text, evaluated on our runs. \"Settles\" means "
                "within the 2 % band at the end of the run (every joint, for the arm); "
                "\"active\" that the applied input sat on a bound at some time; times and "
                "overshoots of the arm are those of its worse joint.")
_ARM_AUDIT_NOTE = ("The arm has no gravity, so it needs no input at rest and every Case D "
                   "level can hold the references. Eq. (48)'s Coriolis vector as printed is "
                   "not the one of its mass matrix: with u = 0 the kinetic energy "
                   "0.5 theta'^T M theta' must stay constant, and with the printed vector it "
                   "does not (RK4 at 1 ms for 10 s; the textbook vector holds it to "
                   "integrator accuracy).")
_AUDIT_NOTE = ("Holding q1 = 0.6 rad at rest needs u = M g L sin(0.6): the spring carries the "
               "link's weight and the motor holds the spring. With Table 2 (g = 9.81) that is "
               "5.539 N m, more than every Case B level and five times the largest input the "
               "paper reports for MPC-FL in Case A. With g = 1 (M g L = 1) it is 0.565 N m, "
               "which lies between the paper's two smallest levels and below every input "
               "range it reports.")
