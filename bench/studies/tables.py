"""The paper-vs-ours tables of ``bench compare``: Tables 3, 4, 6 and 7, cell by cell.

:func:`comparison_table` sets the paper's published values beside ours, :func:`with_status`
adds the status of each run that is not ``ok``, :func:`markdown` writes a frame as a
Markdown table (every Markdown file of ``bench compare`` uses it); the notes above each
table are here too. :mod:`bench.studies.compare` writes the files.
"""

from __future__ import annotations

import math

import pandas as pd

from bench import paper
from bench.experiments import most_serious, status_word

CONTROLLERS = ("sdre", "mpc_tsf", "lqt_fl", "mpc_fl")  # the paper's row order
TABLE_METRICS = ("rise_time_s", "settling_time_s", "overshoot", "u_min", "u_max", "rmse")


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
    the paper's; compute time is left to :func:`bench.studies.timing.timing_table`. With
    ``u_rest``, the input that holds the reference at rest with the stated parameters, a
    ``physics`` column flags the published cells that cannot come from the stated model: a
    largest input below ``u_rest``, or a settling time at a level below ``u_rest``.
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
