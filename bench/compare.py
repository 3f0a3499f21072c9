"""``bench compare``: the paper's flexible-joint study regenerated beside the paper's values.

It runs (or reuses up-to-date results of) the paper's cases, with the paper's
stated parameters and with the clearly named variant ``g = 1`` (see
:func:`audit`), and writes under ``results/paper/``:

* ``table3.{csv,md}`` and ``table4.{csv,md}``: for every controller, constraint
  level and metric, the paper's value, ours, and the difference, with a mark
  where one side is N/A and the other is not;
* ``claims.md``: each claim of the paper's text, reproduced or not, with the numbers;
* ``audit.md``: the physical consistency audit;
* ``timing.md``: compute time per controller, and the ratios beside the paper's;
* ``lqt_forms.md``: the three LQT-FL tracking forms against the paper's LQT-FL;
* ``fig3.png`` ... ``fig8.png``: the counterparts of Figures 3-8.

Everything but ``timing.md`` is deterministic, so that a test can check that the
committed files are what the code produces now.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from bench import paper
from bench.config import ExperimentConfig, load
from bench.experiments import RunResult, plan, run_many

#: The paper's flexible-joint cases, by config file stem.
STATED = {"A": "flexjoint_caseA", "B": "flexjoint_caseB"}
VARIANT = {"A": "flexjoint_caseA_variant_g1", "B": "flexjoint_caseB_variant_g1"}
TABLE_OF_CASE = {"A": 3, "B": 4}
CONTROLLERS = ("sdre", "mpc_tsf", "lqt_fl", "mpc_fl")  # the paper's row order
LQT_FORMS = ("error", "integral", "augmented")
FIGURES = {("A", "none"): 3, ("B", "±4.5"): 4, ("B", "±1.9"): 5, ("B", "±1.8"): 6,
           ("B", "±0.59"): 7, ("B", "±0.56"): 8}
TABLE_METRICS = ("rise_time_s", "settling_time_s", "overshoot", "u_min", "u_max", "rmse")


# --- running ------------------------------------------------------------------------------
def code_hash() -> str:
    """Return a hash of the package's source, so that cached results expire with the code."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.rglob("*")):
        if path.suffix in (".py", ".csv") and "__pycache__" not in path.parts:
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _config_hash(cfg: ExperimentConfig) -> str:
    return hashlib.sha256(json.dumps(cfg.raw, sort_keys=True).encode()).hexdigest()[:16]


def _lqt_form_configs(cfg: ExperimentConfig) -> ExperimentConfig:
    """Return ``cfg`` with only LQT-FL, once per tracking form, named ``lqt_fl[form]``."""
    base = next(c for c in cfg.controllers if c.name == "lqt_fl")
    ctrls = tuple(dataclasses.replace(base, label=f"lqt_fl[{f}]",
                                      params=dataclasses.replace(base.params, form=f))
                  for f in LQT_FORMS)
    raw = dict(cfg.raw, lqt_forms=list(LQT_FORMS))
    return dataclasses.replace(cfg, name=f"{cfg.name}_lqt_forms", controllers=ctrls, raw=raw)


@dataclass
class CaseResult:
    """The metrics of one config, and its runs if they were run now (not reused)."""

    cfg: ExperimentConfig
    metrics: pd.DataFrame
    runs: list[RunResult] | None


def run_cases(cfgs: dict[str, ExperimentConfig], cache: Path, jobs: int = 2,
              reuse: bool = True,
              progress: Callable[[int, int], None] | None = None) -> dict[str, CaseResult]:
    """Run every config (all in one process pool), or reuse cached metrics that are current.

    Cached metrics live in ``cache/<name>/metrics.csv`` beside a ``key.json`` holding the
    hashes of the code and of the resolved config.
    """
    from bench.results import atomic_write, metrics_frame, read_metrics

    key = {name: {"code": code_hash(), "config": _config_hash(c)} for name, c in cfgs.items()}
    out: dict[str, CaseResult] = {}
    todo = []
    for name, cfg in cfgs.items():
        mpath, kpath = cache / name / "metrics.csv", cache / name / "key.json"
        if reuse and mpath.exists() and kpath.exists() and \
                json.loads(kpath.read_text()) == key[name]:
            out[name] = CaseResult(cfg, read_metrics(mpath), None)
        else:
            todo += [(name, cfg, spec) for spec in plan(cfg)]
    done = [0]

    def tick(spec, res):
        done[0] += 1
        if progress is not None:
            progress(done[0], len(todo))

    results = run_many([(cfg, spec) for _, cfg, spec in todo], jobs, tick)
    for name in dict.fromkeys(n for n, _, _ in todo):
        runs = [r for (n, _, _), r in zip(todo, results) if n == name]
        df = metrics_frame([row for r in runs for row in r.rows])
        mpath = cache / name / "metrics.csv"
        atomic_write(mpath, lambda p, df=df: df.to_csv(p, index=False, float_format="%.10g"))
        atomic_write(cache / name / "key.json",
                     lambda p, k=key[name]: p.write_text(json.dumps(k) + "\n"))
        out[name] = CaseResult(cfgs[name], df, runs)
    return out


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


def _by(df, level, metric, controllers=CONTROLLERS):
    return {c: _ours(df, c, level, "q1", metric) for c in controllers}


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
    return {c for c, v in _by(df, level, "settling_time_s").items() if not math.isnan(v)}


def _active(df, level):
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
    return _ours(df, c, "none", "q1", "u_max") - _ours(df, c, "none", "q1", "u_min")


CLAIMS = (
    Claim("A", "SDRE and LQT-FL responses have overshoots (beyond the 2 % band)",
          _overshoot_above("none", ("sdre", "lqt_fl"))),
    Claim("A", "MPC-FL and MPC-TSF give smooth responses (overshoot within the 2 % band)",
          _overshoot_below("none", ("mpc_fl", "mpc_tsf"))),
    Claim("A", "MPC-FL has the smallest settling time",
          _smallest("none", "settling_time_s", "mpc_fl")),
    Claim("A", "LQT-FL has the smallest rise time", _smallest("none", "rise_time_s", "lqt_fl")),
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
    Claim("B", "at ±0.59 only LQT-FL, MPC-TSF and MPC-FL track",
          _set_is(_tracking, "±0.59", {"lqt_fl", "mpc_tsf", "mpc_fl"}, "settle")),
    Claim("B", "at ±0.56 only MPC-FL and LQT-FL track",
          _set_is(_tracking, "±0.56", {"mpc_fl", "lqt_fl"}, "settle")),
)


def claims_table(ours: dict[str, pd.DataFrame], variant: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Return each claim's verdict with the stated parameters and with the variant."""
    rows = []
    for c in CLAIMS:
        ok, ev = c.check(ours[c.case])
        row = {"case": c.case, "claim": c.text, "stated parameters": _verdict(ok),
               "evidence (stated)": ev}
        if variant:
            ok_v, ev_v = c.check(variant[c.case])
            row.update({"variant g = 1": _verdict(ok_v), "evidence (variant)": ev_v})
        rows.append(row)
    return pd.DataFrame(rows)


def _verdict(ok: bool) -> str:
    return "reproduced" if ok else "not reproduced"


# --- physical consistency audit -----------------------------------------------------------
def audit_table(cfgs: dict[str, ExperimentConfig], published: pd.DataFrame | None = None
                ) -> pd.DataFrame:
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
def timing_table(stated_a: pd.DataFrame, published: pd.DataFrame | None = None) -> pd.DataFrame:
    """Return compute time per controller in Case A, with ratios to MPC-FL beside the paper's."""
    pub = paper.load() if published is None else published
    t3 = pub[(pub.table == 3) & (pub.metric == "compute_time_s")]
    p = {r.controller: float(r.value) for r in t3.itertuples()}
    ours = {c: _ours(stated_a, c, "none", "q1", "compute_time_s") for c in CONTROLLERS}
    per = {c: _ours(stated_a, c, "none", "q1", "compute_per_step_us") for c in CONTROLLERS}
    return pd.DataFrame([{"controller": c, "paper [s]": p[c], "paper / MPC-FL": p[c] / p["mpc_fl"],
                          "ours, 10,000 steps [s]": ours[c], "ours, median per step [µs]": per[c],
                          "ours / MPC-FL": ours[c] / ours["mpc_fl"]} for c in CONTROLLERS])


# --- figures ------------------------------------------------------------------------------
def write_figures(out: Path, case_results: dict[str, CaseResult], names: dict[str, str],
                  suffix: str = "") -> list[Path]:
    """Write ``fig3.png`` .. ``fig8.png`` from the runs that were run now."""
    from bench import plots

    written = []
    for (case, level), num in FIGURES.items():
        cr = case_results[names[case]]
        if cr.runs is None:
            continue
        runs = [(r.spec.controller.label, r.trajectory) for r in cr.runs
                if r.spec.bounds.label == level and r.trajectory is not None]
        bounds = next(r.spec.bounds for r in cr.runs if r.spec.bounds.label == level)
        path = out / f"fig{num}{suffix}.png"
        what = "no input constraints" if level == "none" else f"input constraints {level} N m"
        title = f"Figure {num}: flexible joint, {what}{' (variant g = 1)' if suffix else ''}"
        plots.plot_level(path, runs, cr.cfg.make_plant(), bounds, cr.cfg.reference, title)
        written.append(path)
    return written


# --- everything ---------------------------------------------------------------------------
def compare(config_dir: Path, out: Path, jobs: int = 2, reuse: bool = True,
            progress: Callable[[int, int], None] | None = None, variant: bool = True
            ) -> tuple[dict[str, Path], dict[str, CaseResult]]:
    """Run the flexible-joint study and write every table, claim, audit and figure.

    With ``variant=False`` only the paper's stated parameters are run (the paper's 24
    runs and the three LQT-FL forms), and the tables have no variant columns.
    Returns the files written, by name, and the results of every config.
    """
    from bench.results import atomic_write

    groups = (STATED, VARIANT) if variant else (STATED,)
    # compare keeps metrics and figures, not time series
    cfgs = {n: dataclasses.replace(load(config_dir / f"{n}.toml"), timeseries=False)
            for g in groups for n in g.values()}
    forms = {f"{g['A']}_lqt_forms": _lqt_form_configs(cfgs[g["A"]]) for g in groups}
    res = run_cases({**cfgs, **forms}, out / "runs", jobs, reuse, progress)
    stated = {k: res[n].metrics for k, n in STATED.items()}
    variant = {k: res[n].metrics for k, n in VARIANT.items()} if variant else {}
    written: dict[str, Path] = {}

    def put(name: str, text: str) -> None:
        path = out / name
        atomic_write(path, lambda p: p.write_text(text))
        written[name] = path

    plant = cfgs[STATED["A"]].make_plant()
    u_rest = float(plant.equilibrium(cfgs[STATED["A"]].reference)[1][0])
    for case, tno in TABLE_OF_CASE.items():
        df = comparison_table(tno, stated[case], variant.get(case), u_rest=u_rest)
        put(f"table{tno}.csv", df.to_csv(index=False, float_format="%.4f"))
        put(f"table{tno}.md", f"# Table {tno}, regenerated\n\n{_TABLE_NOTE}\n\n" + markdown(df))
    cl = claims_table(stated, variant)
    put("claims.md", "# The paper's claims, checked\n\n" + _CLAIMS_NOTE + "\n\n" + markdown(cl))
    a, pr = audit_table({g["B"]: cfgs[g["B"]] for g in groups})
    put("audit.md", "# Physical consistency audit\n\n" + _AUDIT_NOTE + "\n\n" + markdown(a) +
        "\n" + markdown(pr))
    forms_df = _lqt_forms_table(res, stated["A"])
    put("lqt_forms.md", "# LQT-FL: which tracking form resembles the paper?\n\n"
        "Case A, each form of `lqt_fl` (see `bench/controllers/lqt_fl.py`) beside the "
        "paper's LQT-FL row of Table 3.\n\n" + markdown(forms_df))
    put("timing.md", "# Compute time, Case A\n\nMeasured in this run; it varies from run to "
        "run (the machine is shared), the ratios less so.\n\n" +
        markdown(timing_table(stated["A"]), 2))
    figs = write_figures(out, res, STATED)
    if variant:
        figs += write_figures(out, res, VARIANT, "_variant_g1")
    for p in figs:
        written[p.name] = p
    return written, res


def _lqt_forms_table(res: dict[str, CaseResult], stated_a: pd.DataFrame) -> pd.DataFrame:
    pub = paper.load()
    lq = pub[(pub.table == 3) & (pub.controller == "lqt_fl")]
    rows = [{"form": "paper (Table 3)", **{m: paper.as_number(v) for m, v in
                                           zip(lq.metric, lq.value) if m in TABLE_METRICS}}]
    for suffix, name in (("", STATED["A"]), (" (variant g = 1)", VARIANT["A"])):
        if f"{name}_lqt_forms" not in res:
            continue
        df = res[f"{name}_lqt_forms"].metrics
        for f in LQT_FORMS:
            r = df[df.controller == f"lqt_fl[{f}]"].iloc[0]
            rows.append({"form": f + suffix, **{m: float(r[m]) for m in TABLE_METRICS}})
    return pd.DataFrame(rows, columns=["form", *TABLE_METRICS])


_TABLE_NOTE = ("`paper` is the published value (N/A: \"values much greater than the others or "
               "non-existent\"); `ours` is with the paper's stated parameters (Table 2), "
               "`ours_variant` with g = 1; `diff` is ours minus the paper's; `mark` flags a "
               "cell where one side is N/A and the other is not. Our missing values (—) do "
               "not exist: the output never reached 90 % or never settled in the 2 % band. "
               "`physics` flags published values that cannot come from the stated parameters: "
               "with Table 2, holding q1 = 0.6 rad at rest takes M g L sin(0.6) = 5.539 N m, "
               "so no input range that stays below it and no level below it can end at the "
               "reference (see audit.md).")
_CLAIMS_NOTE = ("Each claim of Section 4.1's text, evaluated on our runs. \"Settles\" means "
                "within the 2 % band at the end of the run; \"active\" that the applied input "
                "sat on a bound at some time.")
_AUDIT_NOTE = ("Holding q1 = 0.6 rad at rest needs u = M g L sin(0.6): the spring carries the "
               "link's weight and the motor holds the spring. With Table 2 (g = 9.81) that is "
               "5.539 N m, more than every Case B level and five times the largest input the "
               "paper reports for MPC-FL in Case A. With g = 1 (M g L = 1) it is 0.565 N m, "
               "which lies between the paper's two smallest levels and below every input "
               "range it reports.")
