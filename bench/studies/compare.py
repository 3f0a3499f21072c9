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

Its pieces are modules of their own: the comparison tables (:mod:`bench.studies.tables`),
the claims (:mod:`bench.studies.claims`), the audit (:mod:`bench.studies.audits`), the
timing tables (:mod:`bench.studies.timing`) and the runs beyond the paper, ``beyond.md``
(:mod:`bench.studies.beyond`); this module runs the cases, draws the figures and writes
the files.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench import paper, registry
from bench.config import ExperimentConfig, load
from bench.experiments import RunResult, run_sweeps, status_summary
from bench.experiments.outputs import _curves
from bench.studies.audits import (
    _ARM_AUDIT_NOTE,
    _AUDIT_NOTE,
    _MOMENTUM_NOTE,
    audit_table,
    energy_audit,
    momentum_audit,
)
from bench.studies.beyond import (
    _BEYOND_NOTE,
    _REACHABLE_NOTE,
    BEYOND_TIMES,
    _have_casadi,
    beyond_table,
    beyond_timing,
)
from bench.studies.claims import _CLAIMS_NOTE, claims_table
from bench.studies.tables import (
    _ARM_PHYSICS,
    _JOINT_PHYSICS,
    _TABLE_NOTE,
    TABLE_METRICS,
    _run_statuses,
    comparison_table,
    markdown,
    with_status,
)
from bench.studies.timing import timing_table

LQT_FORMS = ("error", "integral", "augmented")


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
BEYOND = {JOINT.title: ("beyond_flexjoint", "reachable_flexjoint", "reachable_flexjoint_g1"),
          ARM.title: ("beyond_twolink", "reachable_twolink")}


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
    reused only if it was made by this code (:func:`bench.registry.runs_code_key`) with
    the same ``experiment.engine`` setting; a run without such a record (missing, damaged,
    older code) is run again. ``progress(done, total)`` counts the runs that ran.
    """
    from bench.results import metrics_frame

    names = list(cfgs)
    total = [0]
    done = [0]

    def left(n):  # what is left to run (the saved runs read once, by the runner)
        total[0] = n

    def finished(spec, res):
        done[0] += 1
        if progress is not None:
            progress(done[0], total[0])

    work = [(cfgs[n], cache / n) for n in names]
    got = run_sweeps(work, jobs, resume=reuse, overwrite=True, progress=finished,
                     curves=True, code=registry.runs_code_key(), outputs=False,
                     left=left, trajectories=True)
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


def beyond_figure_tasks(out: Path, case_results: dict[str, CaseResult]) -> list[tuple]:
    """Return figure tasks (``beyond_<config>__<level>.png``) for the beyond runs."""
    return [_level_task(out / f"{name}__{b.slug}.png", cr, b,
                        f"Beyond the paper ({name}): {cr.cfg.plant}, "
                        f"{_what(b.label, cr.cfg.make_plant())}")
            for name, cr in case_results.items() for b in cr.cfg.levels
            if cr.ran_now or not (out / f"{name}__{b.slug}.png").exists()]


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
        extra = {n: dataclasses.replace(load(config_dir / f"{n}.toml"), timeseries=False,
                                        engine=engine)
                 for st in studies for n in BEYOND[st.title]}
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
        parts = [beyond_table({n: res[n].metrics for n in extra if n.startswith(start)})
                 for start in ("beyond_", "reachable_")]
        timing_md.append("## Beyond the paper (beyond.md's runs)\n\nMedian and 90th "
                         "percentile time per sample; `x MPC-FL` is the ratio of medians at "
                         "the same case and level.\n\n"
                         + "\n".join(f"{head}\n\n{markdown(beyond_timing(bt))}" for head, bt in
                                     zip(("NMPC and MPC-JL beside MPC-FL (beyond.md's first "
                                          "part):", "The reachable target and the bounds "
                                          "along the horizon (its second part):"), parts)
                                     if len(bt)))
        put("beyond.md", "\n\n".join(
            f"{note}\n\n{markdown(bt.drop(columns=list(BEYOND_TIMES)), 4)}"
            for note, bt in zip((_BEYOND_NOTE, _REACHABLE_NOTE), parts) if len(bt)) + "\n")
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
