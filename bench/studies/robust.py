"""Robustness studies: ``bench robust CONFIG [CONFIG ...]`` (issue 15, item 3).

Each config is one perturbation, named by its ``experiment.name``: its ``[robustness]``
table draws the truth's plant parameters (:mod:`bench.sampling`), the controllers keep the
nominal model. Its draws run through the sweep runner (:func:`bench.experiments.run_sweep`)
into ``<out>/<name>/``, and its nominal run (the config without the table: the truth is the
model) into ``<out>/<name>/nominal/``, so run keys, ``--resume``, ``--jobs``, a Dask
scheduler and the per-run atomic files are those of ``bench run``. Every run keeps its
curves for the envelope figures (``runs/<key>.curves.npz``, or its time series when
``experiment.timeseries`` is on; see :func:`bench.experiments.run_sweep`).

Under ``<out>`` the study writes, each atomically (:func:`bench.results.atomic_write`):

``robustness.csv``
    a row per draw x controller x level x output: the perturbation, the draw and its seed,
    the drawn (``plant.<p>``) and nominal (``model.<p>``) values, the metrics and status;
``summary.csv`` and ``robustness.md``
    per perturbation x controller x level x output: the draws, the success rate (status
    ``ok``), median, p90 and worst RMSE and settling time, worst overshoot, the count of
    each status, and the nominal run's RMSE, settling time and status;
``rmse_box.png`` and ``envelope_<perturbation>_<level>.png``
    the figures (:func:`rmse_box_figure`, :func:`envelope_figure`);
``robustness.schema.json``, ``summary.schema.json``
    the data dictionaries of the two CSV files (:mod:`bench.schema`'s format);
``robust.json``
    the stamp: which configs' studies the folder holds (another set is refused without
    ``--resume`` or ``--overwrite``).

Statistics (median, p90, worst) are over the finite values of the draws that neither
diverged nor failed; those are counted apart (``n_diverged``, ``n_failed``), as are the
draws whose output never settles (their settling time does not exist).
"""

from __future__ import annotations

import glob
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from bench import experiments
from bench.config import ExperimentConfig
from bench.errors import ConfigError
from bench.experiments.outputs import _curves

#: The folder, under a perturbation's, of its nominal run.
NOMINAL_DIR = "nominal"
#: The stamp of a study's output folder.
STAMP = "robust.json"
#: The metric columns of ``robustness.csv`` (from ``metrics.csv``), in order.
METRICS = ("rise_time_s", "settling_time_s", "overshoot", "u_min", "u_max", "rmse", "y_final",
           "diverged_at_s", "qp_failures", "qp_max_iter_hits", "qp_inaccurate", "fallbacks")
#: The status words counted in ``summary.csv`` (``n_<word>``, spaces as ``_``).
WORDS = ("ok", "not tracking", "degraded", "diverged", "failed")
#: Status words of a run whose metrics are not counted in the statistics.
BROKEN = ("diverged", "failed")

#: The columns of ``summary.csv`` and what each is.
SUMMARY_FIELDS: dict[str, tuple[str, str, str]] = {  # name: (type, unit, description)
    "perturbation": ("string", "", "the perturbation: experiment.name of its config"),
    "controller": ("string", "", "the controller's label"),
    "constraint": ("string", "", "the constraint level: its label (none, ±1.8, ...), in the "
                   "input's unit"),
    "output": ("string", "", "the output measured"),
    "draws": ("integer", "", "draws of the perturbation (runs of this controller and level)"),
    "success_rate": ("number", "", "share (0 to 1) of the draws whose status is ok: the "
                     "output settles within the settling band and stays there to the end, "
                     "every metric exists, no sample had a QP failure, a cap hit, an "
                     "inaccurate solve or a fallback, the state never left the envelope, "
                     "nothing failed"),
    "rmse_median": ("number", "output", "median RMSE over the draws neither diverged nor "
                    "failed"),
    "rmse_p90": ("number", "output", "90th percentile (linear) of the same RMSEs"),
    "rmse_worst": ("number", "output", "largest of the same RMSEs"),
    "settling_median": ("number", "s", "median settling time over the draws neither diverged "
                        "nor failed whose output settles"),
    "settling_p90": ("number", "s", "90th percentile (linear) of the same settling times"),
    "settling_worst": ("number", "s", "largest of the same settling times"),
    "overshoot_worst": ("number", "output", "largest overshoot over the draws neither "
                        "diverged nor failed"),
    **{f"n_{w.replace(' ', '_')}": ("integer", "", f"draws whose status is {w}")
       for w in WORDS},
    "nominal_rmse": ("number", "output", "RMSE of the nominal run (no draw: the truth is "
                     "the model)"),
    "nominal_settling_time_s": ("number", "s", "settling time of the nominal run"),
    "nominal_status": ("string", "", "status of the nominal run"),
}
#: The columns of ``robustness.csv`` that are not those of ``metrics.csv``.
OWN_FIELDS: dict[str, tuple[str, str, str]] = {
    "perturbation": SUMMARY_FIELDS["perturbation"],
    "outcome": ("string", "", "the status's first word: ok, not tracking, degraded, "
                "diverged or failed"),
}


@dataclass(frozen=True)
class Study:
    """One perturbation: its draws' config (time series on) and its nominal config."""

    name: str
    cfg: ExperimentConfig
    nominal: ExperimentConfig
    drawn: tuple[str, ...]
    #: The board's ``experiment.name`` when it is an entry of one (``robustness.
    #: perturbations``, :func:`perturbations`), else empty; and the board's
    #: ``experiment.output`` if its config writes one.
    board: str = ""
    board_output: str = ""

    def parts(self, out: Path) -> tuple:
        """Return ``((draws' config, its folder), (nominal config, its folder))``."""
        return (self.cfg, self.folder(out)), (self.nominal, self.nominal_folder(out))

    def folder(self, out: Path) -> Path:
        """Return the folder of the draws' runs under a study's output folder."""
        return Path(out) / self.name

    def nominal_folder(self, out: Path) -> Path:
        """Return the folder of the nominal run."""
        return Path(out) / self.name / NOMINAL_DIR


class _Read(Exception):
    """The config as read and checked, before any draw is resolved (see :func:`prepare`)."""

    def __init__(self, cfg: ExperimentConfig):
        super().__init__()
        self.cfg = cfg


#: The keys of ``[robustness]`` beside ``robustness.perturbations``.
BOARD_KEYS = ("draws", "seed", "distribution", "perturbations")
#: The files a study writes in its folder: no perturbation (a folder there) may be named so.
RESERVED = frozenset(("robustness.csv", "summary.csv", "robustness.md", STAMP,
                      "robustness.schema.json", "summary.schema.json", "rmse_box.png",
                      ".bench.lock"))
#: A perturbation's name: it names a folder.
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
#: A perturbation name read back from a study's stamp, for ``--overwrite`` to remove its
#: files: a board key (:data:`NAME`) or a config's experiment.name (which may hold ``[ ]``),
#: never a path (``..``).
OLD_NAME = re.compile(r"[A-Za-z0-9_\[\]][A-Za-z0-9_.\-\[\]]{0,99}")
#: The keys of one entry of ``robustness.perturbations`` (:func:`perturbations`).
PERTURBATION_KEYS = ("params", "noise", "delay", "disturbance", "distribution", "draws")


def prepare(path: Path, draws: int | None = None,
            budget: Callable[[ExperimentConfig], None] | None = None) -> list[Study]:
    """Read a config for a robustness study; ``draws`` overrides ``robustness.draws``.

    A config is one perturbation, or a board of them: a ``robustness.perturbations`` table
    of named perturbations (:func:`perturbations`), one study each.

    ``budget(cfg)`` is called before any draw is resolved, as :func:`bench.config.load`'s
    (``bench robust`` refuses work past the ceiling, :func:`bench.workload.refuse`), with
    the number of draws ``draws`` sets.

    Raises
    ------
    ConfigError
        On a config that does not load, has no ``[robustness]`` table or has a ``[sweep]``.
    """
    from bench import config as cfg_mod

    data = cfg_mod.read(path)
    board = data.get("experiment") if isinstance(data.get("experiment"), dict) else {}
    return [_prepare(d, Path(path), draws, budget, where, own, board)
            for d, where, own in perturbations(data, Path(path))]


def perturbations(data: dict, path: Path) -> list[tuple[dict, str | None, tuple]]:
    """Return a config's perturbations: ``(document, entry key, entry's keys)`` each.

    Without ``robustness.perturbations`` the config is one (``(data, None, ())``). With it::

        [robustness]
        draws = 100
        seed = 1
        [robustness.perturbations]
        K_10 = { params = { K = 0.1 } }
        delay_1 = { delay = 1 }

    each entry is one perturbation named by its key (its ``experiment.name``), with the
    shared ``seed`` (and ``draws`` and ``distribution``, which it may set for itself: a
    perturbation that draws nothing, a delay or a disturbance alone, is the same run at
    every draw, and one draw says it all) and its own ``params``, ``noise``, ``delay``
    and ``disturbance``. A perturbation key beside the table is refused (it would be
    unclear which entries it joins).
    """
    section = data.get("robustness")
    if not isinstance(section, dict) or "perturbations" not in section:
        return [(data, None, ())]
    table, key = section["perturbations"], "robustness.perturbations"
    if not isinstance(table, dict) or not table:
        raise ConfigError(path, key, "a non-empty table of named perturbations, each a "
                          f"table of {', '.join(PERTURBATION_KEYS)}", table)
    for k in section:
        if k in PERTURBATION_KEYS and k not in ("distribution", "draws"):
            raise ConfigError(path, f"robustness.{k}", "no perturbation key beside "
                              "robustness.perturbations (write it in each perturbation)",
                              show_got=False)
    unknown = sorted(set(section) - set(BOARD_KEYS))
    if unknown:
        raise ConfigError(path, f"robustness.{unknown[0]}", f" (known keys beside "
                          f"robustness.perturbations: {', '.join(BOARD_KEYS)})", unknown=True)
    if isinstance(data.get("sweep"), dict) or "sweep" in data:
        raise ConfigError(path, "sweep", "no [sweep] in a board (bench robust runs no sweep "
                          "points: write the values in [plant] and [[controller]])",
                          show_got=False)
    shared = {k: v for k, v in section.items() if k != "perturbations"}
    out = []
    for name, entry in table.items():
        where = f"{key}.{name}"
        if not NAME.fullmatch(name):
            raise ConfigError(path, where, "a perturbation name of letters, digits, '_', "
                              "'.' and '-' (it names a folder)", name, show_got=False)
        if not isinstance(entry, dict) or not entry:
            raise ConfigError(path, where, f"a table of {', '.join(PERTURBATION_KEYS)}",
                              entry)
        unknown = sorted(set(entry) - set(PERTURBATION_KEYS))
        if unknown:
            raise ConfigError(path, f"{where}.{unknown[0]}", f" (known keys here: "
                              f"{', '.join(PERTURBATION_KEYS)})", unknown=True)
        if not set(entry) & {"params", "noise", "delay", "disturbance"}:
            raise ConfigError(path, where, "a perturbation: one of params, noise, delay and "
                              "disturbance at least", entry)
        experiment = data.get("experiment")
        experiment = dict(experiment, name=name) if isinstance(experiment, dict) else experiment
        out.append((dict(data, experiment=experiment, robustness={**shared, **entry}), where,
                    tuple(entry)))
    return out


def _prepare(data: dict, path: Path, draws: int | None, budget, where: str | None,
             own: tuple = (), board_of: dict | None = None) -> Study:
    """:func:`prepare` of one perturbation's document.

    ``where``: the key of its entry in ``robustness.perturbations``, if any; ``own``: the
    entry's keys (an error in one of them is named under ``where``).
    """
    from bench import config as cfg_mod

    def read(c):  # every check of the file done, no draw resolved yet: stop there
        raise _Read(c)

    try:
        try:
            cfg_mod.load_data(data, path, budget=read)
        except _Read as got:
            cfg = got.cfg
        else:  # pragma: no cover - load calls its budget on every config
            raise AssertionError("bench.config.load did not call its budget")
        section = (cfg.raw or {}).get("robustness")
        if not section:
            raise ConfigError(path, "robustness", "a [robustness] table (bench robust runs "
                              "its draws; see bench/sampling.py)", show_got=False)
        if (cfg.raw or {}).get("sweep"):
            raise ConfigError(path, "sweep", "no [sweep] beside [robustness] in bench robust "
                              "(run such a config with bench run)", show_got=False)
        # --draws sets the count (the first N draws of the plan); a board entry's own count
        # (a perturbation that draws nothing: one run says it all) is a ceiling it keeps
        n = draws if draws is None or "draws" not in own else min(draws, section["draws"])
        raw = cfg.raw if n is None else dict(cfg.raw, robustness=dict(section, draws=n))
        # a draw depends on (seed, d) alone: --draws N gives the first N draws of the plan
        cfg = cfg_mod._resolve_sweep(raw, cfg.source, budget=budget)
    except ConfigError as exc:  # a key of the entry: named as written
        head = exc.key.split(".")[1] if exc.key.startswith("robustness.") else ""
        if where is None or head not in own:
            raise
        raise ConfigError(exc.file, where + exc.key[len("robustness"):], exc.expected,
                          exc.got, show_got=exc.show_got, unknown=exc.unknown) from None
    # no figures in the perturbations' folders: the study draws its own (the sweep figures
    # of a 100-draw perturbation took 7 s in this process, a third of a 400-run board)
    cfg = replace(cfg, plots=False)
    nominal = replace(cfg, points=(), point_keys=(),
                      raw={k: v for k, v in cfg.raw.items() if k != "robustness"})
    board = board_of or {}
    return Study(cfg.name, cfg, nominal, tuple(sorted(section.get("params") or {})),
                 board=str(board.get("name", "")) if where is not None else "",
                 board_output=str(board.get("output", "")) if where is not None else "")


def default_output(studies: Sequence[Study]) -> Path:
    """Return where ``bench robust`` writes without ``--out``.

    A board's ``experiment.output`` (``results/robustness/<board>`` for the shipped ones:
    the command regenerates the committed board in place); else
    ``results/robust/<first perturbation's name>``.
    """
    first = studies[0]
    if first.board:
        return Path(first.board_output or Path("results") / "robust" / first.board)
    return Path("results") / "robust" / first.name


def check(studies: Sequence[Study], out: Path, resume: bool, overwrite: bool,
          jobs: int = 1) -> None:
    """Refuse, before any run, what the runs would refuse: bad settings, a taken folder.

    ``jobs``: a study's draws are checked in that many worker processes (as a sweep's
    points are, :func:`bench.experiments.check`).

    Raises
    ------
    ConfigError
        Two perturbations of one name, a controller the plant rejects, or a folder with
        another study's results (without ``resume`` or ``overwrite``).
    """
    seen: dict[str, Path] = {}
    for s in studies:
        key = f"robustness.perturbations.{s.name}" if s.board else "experiment.name"
        if s.name in seen:
            raise ConfigError(s.cfg.source, key, f"a perturbation name apart from "
                              f"{seen[s.name]}'s", s.name)
        if s.name in RESERVED or s.name.startswith("envelope_"):
            raise ConfigError(s.cfg.source, key, "a perturbation name that is none of the "
                              f"files bench robust writes ({', '.join(sorted(RESERVED))}) "
                              "and does not start as its figures do (envelope_)", s.name,
                              show_got=False)
        seen[s.name] = s.cfg.source
    from bench.results import check_destination

    check_destination(out, "--out")
    own = (Path(out) / STAMP).exists()
    for other in ("sweep.json", "metrics.csv"):  # a bench run's folder, or a perturbation's
        if not own and (Path(out) / other).exists():
            raise ConfigError(studies[0].cfg.source, "--out", f"a folder that is not another "
                              f"command's output ({out} holds {other}: a bench run's, or one "
                              "perturbation's folder of a board)", show_got=False)
    experiments.check_unlocked(Path(out))  # another study writing here: refused now
    stamp = _stamp(studies)
    if not (resume or overwrite) and Path(out).is_dir():  # the same configs, given any way
        try:
            old = json.loads((Path(out) / STAMP).read_text())
        except (OSError, ValueError):
            old = None
        if (old is not None and _settings(old) != _settings(stamp)) or (old is None and
                                                  (Path(out) / "robustness.csv").exists()):
            raise ConfigError(studies[0].cfg.source, "--out", f"a folder without another "
                              f"study's results ({out} holds them; pass --resume to reuse "
                              "the runs that match, --overwrite to replace them, or another "
                              "--out)", show_got=False)
    for s in studies:
        for c, where in s.parts(out):
            experiments.check(c, where, jobs=jobs)
            experiments.guard_output(c, where, resume, overwrite,
                                     experiments.config_hash(c, experiments.plan_runs(c)))
            experiments.check_unlocked(where)


def _settings(stamp) -> list:
    """Return what a stamp says of the runs: the perturbations' names and hashes."""
    got = stamp.get("perturbations") if isinstance(stamp, dict) else None
    # the same perturbations given in any order are the same study
    return sorted(([{k: v for k, v in p.items() if k != "source"} for p in got
                    if isinstance(p, dict)] if isinstance(got, list) else []),
                  key=lambda p: json.dumps(p, sort_keys=True, default=str))


def _stamp(studies: Sequence[Study]) -> dict:
    return {"perturbations": [
        {"name": s.name, "source": str(s.cfg.source),
         "config": experiments.config_hash(s.cfg, experiments.plan_runs(s.cfg)),
         "nominal": experiments.config_hash(s.nominal, experiments.plan_runs(s.nominal))}
        for s in studies]}


def pairs(studies: Sequence[Study]) -> list:
    """Return every run of the studies (draws and nominal), as :func:`plan_runs` pairs."""
    return [p for s in studies for c in (s.cfg, s.nominal) for p in experiments.plan_runs(c)]


def saved(studies: Sequence[Study], out: Path) -> int:
    """Return how many of the studies' runs have a saved result under ``out``."""
    n = 0
    for s in studies:
        for c, where in s.parts(out):
            n += sum((where / experiments.RUNS_DIR / f"{spec.key}.json").exists()
                     for _, spec in experiments.plan_runs(c))
    return n


@dataclass
class Outcome:
    """What a study ran and wrote."""

    results: dict  # perturbation -> (draw results, nominal results)
    robustness: pd.DataFrame
    summary: pd.DataFrame
    written: dict[str, Path]


def run(studies: Sequence[Study], out: Path, jobs: int = 1, scheduler: str | None = None,
        resume: bool = False, overwrite: bool = False,
        progress: Callable | None = None) -> Outcome:
    """Run every perturbation's draws and nominal run, then write the study's files."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # one writer of the study's folder at a time (each perturbation's folder has its own)
    lock = experiments.lock_output(out, studies[0].cfg)
    from bench.experiments.folders import _clean_partials

    try:
        _clean_partials(out)  # what a killed figure worker left, before we write again
        if overwrite and not resume:
            _remove_old_perturbations(out, {s.name for s in studies})
        # one pool for every perturbation's draws and nominal run (experiments.run_sweeps)
        work = [part for s in studies for part in s.parts(out)]
        got = experiments.run_sweeps(work, jobs, scheduler, resume, overwrite, progress,
                                     curves=True)
        results = {s.name: (got[2 * i][0], got[2 * i + 1][0]) for i, s in enumerate(studies)}
        return write(studies, results, out, jobs if scheduler is None else 1)
    finally:
        _clean_partials(out)  # the figure workers are gone: what one killed left
        if lock is not None:
            lock.close()


def _remove_old_perturbations(out: Path, keep: set) -> None:
    """Remove what bench wrote for the perturbations of the folder's old study not in ``keep``.

    ``--overwrite`` with fewer perturbations left the others' folders and envelopes, which
    then read as part of the new study. Only bench's own files go (each folder's stamp
    lists them, :func:`bench.experiments.folders._remove_recorded`), then the folders left
    empty; a file of anyone else keeps its folder.
    """
    from bench.experiments import folders as fo

    try:
        old = json.loads((out / STAMP).read_text())
    except (OSError, ValueError):
        return
    names = [p.get("name") for p in old.get("perturbations", []) if isinstance(p, dict)] \
        if isinstance(old, dict) else []
    for name in names:
        if not isinstance(name, str) or name in keep or name in RESERVED or \
                not OLD_NAME.fullmatch(name):
            continue
        for folder in (out / name / NOMINAL_DIR, out / name):
            try:
                stamp = json.loads((folder / fo.STAMP).read_text())
            except (OSError, ValueError):
                continue
            fo._remove_recorded(folder, fo._recorded_files(folder, stamp))
            for f in (fo.STAMP, fo.LOCK):
                (folder / f).unlink(missing_ok=True)
            for sub in sorted(folder.rglob("*"), key=lambda p: -len(p.parts)):
                if sub.is_dir() and not any(sub.iterdir()):
                    sub.rmdir()
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        for png in out.glob(f"envelope_{glob.escape(name)}_*.png"):
            png.unlink(missing_ok=True)


def robustness_frame(studies: Sequence[Study], results: dict) -> pd.DataFrame:
    """Return ``robustness.csv``: a row per draw x controller x level x output."""
    rows = []
    drawn = list(dict.fromkeys(p for s in studies for p in s.drawn))
    for s in studies:
        for r in results[s.name][0]:
            for row in r.rows:
                st = str(row.get("status", ""))
                rows.append({"perturbation": s.name, "draw": row.get("draw"),
                             "seed": row.get("seed"),
                             **{f"plant.{p}": row.get(f"plant.{p}", math.nan) for p in drawn},
                             **{f"model.{p}": row.get(f"model.{p}", math.nan) for p in drawn},
                             "controller": row["controller"], "constraint": row["constraint"],
                             "output": row["output"],
                             **{m: row.get(m, math.nan) for m in METRICS},
                             "status": st, "outcome": experiments.status_word(st),
                             "run_key": row.get("run_key", ""),
                             "timeseries": f"{s.name}/{row['timeseries']}"
                             if row.get("timeseries") else ""})
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    ints = ["draw", "seed", "qp_failures", "qp_max_iter_hits", "qp_inaccurate", "fallbacks"]
    return df.astype({c: "Int64" for c in ints} | {m: "float64" for m in METRICS if m not in ints})


def _stats(values) -> tuple[float, float, float]:
    v = np.asarray([x for x in values if isinstance(x, (int, float)) and math.isfinite(x)],
                   float)
    if not len(v):
        return math.nan, math.nan, math.nan
    return float(np.median(v)), float(np.percentile(v, 90)), float(np.max(v))


KEYS = ["perturbation", "controller", "constraint", "output"]


def summary_frame(rob: pd.DataFrame, nominal: dict) -> pd.DataFrame:
    """Return ``summary.csv`` from ``robustness.csv``; ``nominal`` maps a key to its row."""
    out = []
    for key, g in rob.groupby(KEYS, sort=False):
        kept = g[~g.outcome.isin(BROKEN)]
        rm, rp, rw = _stats(kept.rmse)
        sm, sp, sw = _stats(kept.settling_time_s)
        over = kept.overshoot[np.isfinite(kept.overshoot)]
        nom = nominal.get(key, {})
        out.append({**dict(zip(KEYS, key)), "draws": len(g),
                    "success_rate": float((g.outcome == "ok").mean()),
                    "rmse_median": rm, "rmse_p90": rp, "rmse_worst": rw,
                    "settling_median": sm, "settling_p90": sp, "settling_worst": sw,
                    "overshoot_worst": float(over.max()) if len(over) else math.nan,
                    **{f"n_{w.replace(' ', '_')}": int((g.outcome == w).sum()) for w in WORDS},
                    "nominal_rmse": float(nom.get("rmse", math.nan)),
                    "nominal_settling_time_s": float(nom.get("settling_time_s", math.nan)),
                    "nominal_status": str(nom.get("status", ""))})
    return pd.DataFrame(out, columns=list(SUMMARY_FIELDS))


def write(studies: Sequence[Study], results: dict, out: Path, jobs: int = 1) -> Outcome:
    """Write the study's files from the runs' results (see the module docstring).

    The figures are drawn in up to ``jobs`` processes.
    """
    from bench import results as res_io
    from bench import schema

    out = Path(out)
    rob = robustness_frame(studies, results)
    nominal = {(s.name, row["controller"], row["constraint"], row["output"]): row
               for s in studies for r in results[s.name][1] for row in r.rows}
    summ = summary_frame(rob, nominal)
    written = {}
    for name, df in (("robustness.csv", rob), ("summary.csv", summ)):
        written[name] = out / name
        res_io.atomic_write(out / name, lambda p, df=df: df.to_csv(p, index=False,
                                                                    float_format="%.10g"))
    first = studies[0]
    plant = first.cfg.make_plant()
    fields = []
    for col, dtype in rob.dtypes.items():
        if col in OWN_FIELDS:
            t, u, text = OWN_FIELDS[col]
            fields.append(schema._field(col, t, u, text))
        else:
            fields += schema.metrics_fields(first.cfg, plant, {col: str(dtype)})
    unit_of = {"input": "", "output": ""}
    for f in schema.metrics_fields(first.cfg, plant, {"overshoot": "float64",
                                                      "u_lower": "float64"}):
        unit_of["output" if f["name"] == "overshoot" else "input"] = f["unit"]
    sfields = [schema._field(n, t, unit_of.get(u, u), text)
               for n, (t, u, text) in SUMMARY_FIELDS.items()]
    for name, flds, what, key in (
            ("robustness", fields, "One row per draw x controller x level x output of a "
             "robustness study (bench robust): the drawn plant parameters, the nominal model's, "
             "the metrics and status of the run (those of the perturbation's metrics.csv).",
             ["perturbation", "run_key", "output"]),
            ("summary", sfields, "One row per perturbation x controller x level x output of "
             "a robustness study: success rate and statistics over the draws, and the "
             "nominal run's.", KEYS)):
        text = json.dumps(schema.table_schema(flds, f"{name}.csv", what, key), indent=2,
                          ensure_ascii=False) + "\n"
        written[f"{name} schema"] = out / f"{name}.schema.json"
        res_io.atomic_write(out / f"{name}.schema.json",
                            lambda p, text=text: p.write_text(text, encoding="utf-8"))
    written["robustness.md"] = out / "robustness.md"
    md = markdown(studies, summ)
    res_io.atomic_write(out / "robustness.md", lambda p: p.write_text(md, encoding="utf-8"))
    written.update(figures(studies, results, rob, summ, out, jobs))
    written[STAMP] = out / STAMP
    stamp = json.dumps(_stamp(studies)) + "\n"
    res_io.atomic_write(out / STAMP, lambda p: p.write_text(stamp))
    return Outcome(results, rob, summ, written)


def _g(v, digits=4) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}g}"


def markdown(studies: Sequence[Study], summ: pd.DataFrame) -> str:
    """Return ``robustness.md``: the summary per perturbation, and what its columns mean."""
    lines = ["# Robustness", "",
             "Each perturbation's controllers, built on the nominal model, run against "
             "seeded draws of the plant's parameters ([robustness], bench/sampling.py); the "
             "nominal run is the same config with the truth equal to the model.", "",
             "A draw succeeds when its status is `ok` (bench.experiments.run_status): the "
             "output is within the settling band at the end and every metric exists, no "
             "sample had a QP failure, an iteration-cap hit, an inaccurate solve or a "
             "fallback, the state never left the envelope (experiment.state_limit), and "
             "nothing failed. Median, p90 and worst are over the draws that neither diverged "
             "nor failed (settling: those that settle); diverged and failed draws are "
             "counted apart. The status words are those of README 'Metrics and statuses'.",
             "",
             "Success looks at the end of the run, not the way there: a draw that swings far "
             "and comes back into the band is `ok`, and the worst overshoot says how far it "
             "went. A run counts as diverged only once its state leaves "
             "experiment.state_limit; one that ends far off inside it is `not tracking`.", ""]
    lines += glance(studies, summ)
    from bench.plants.base import units

    plant = studies[0].cfg.make_plant()
    shared = set(units(plant, "output"))
    unit = f" [{shared.pop()}]" if len(shared) == 1 and "" not in shared else ""
    for s in studies:
        d = summ[summ.perturbation == s.name]
        lines += [f"## {s.name}", "",
                  f"{describe(s)}, from `{s.cfg.source}`.", "",
                  f"| controller | level | output | success | median RMSE{unit} | p90 "
                  f"RMSE{unit} | worst RMSE{unit} | nominal RMSE{unit} | median settling [s] "
                  f"| p90 settling [s] | worst settling [s] | worst overshoot{unit} | ok / not "
                  "tracking / degraded / diverged / failed |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in d.itertuples():
            counts = " / ".join(str(getattr(r, f"n_{w.replace(' ', '_')}")) for w in WORDS)
            lines.append(f"| {r.controller} | {r.constraint} | {r.output} | "
                         f"{r.success_rate:.0%} | {_g(r.rmse_median)} | {_g(r.rmse_p90)} | "
                         f"{_g(r.rmse_worst)} | {_g(r.nominal_rmse)} | "
                         f"{_g(r.settling_median)} | {_g(r.settling_p90)} | "
                         f"{_g(r.settling_worst)} | {_g(r.overshoot_worst)} | {counts} |")
        lines.append("")
    lines += ["## Files and columns", "",
              "`robustness.csv` (described in `robustness.schema.json`): one row per draw x "
              "controller x level x output; `perturbation`, `outcome` (the status's first "
              "word) and the columns of the perturbation's `metrics.csv` (`draw`, `seed`, "
              "`plant.<p>` drawn, `model.<p>` nominal, the metrics, `status`, `run_key`, "
              "`timeseries` relative to this folder).", "",
              "`summary.csv` (described in `summary.schema.json`), one row per perturbation x "
              "controller x level x output:", ""]
    lines += [f"- `{n}`: {text}" for n, (_, _, text) in SUMMARY_FIELDS.items()]
    lines += ["", "Figures: `rmse_box.png` (RMSE over the draws per controller and "
              "perturbation; diverged or failed draws counted in the tick label, not drawn; "
              "x: the nominal run), `envelope_<perturbation>_<level>.png` (per controller, "
              "the min-max band and the median of y(t) over the draws, the nominal run and "
              "the reference).", "",
              "Each perturbation's runs are under `<perturbation>/` (as `bench run` writes "
              "them) and its nominal run under `<perturbation>/nominal/`.", ""]
    return "\n".join(lines)


def describe(s: Study) -> str:
    """Return what a perturbation is, in words: its draws, spreads, noise, delay, disturbance."""
    rob = s.cfg.raw["robustness"]
    parts = []
    if _spreads(s):
        dist = rob.get("distribution") or "uniform"
        parts.append(f"{dist} relative spread " +
                     ", ".join(f"{n} ±{sp:g}" for n, sp in _spreads(s)))
    if rob.get("noise"):
        parts.append("measurement noise (std) " +
                     ", ".join(f"{k} {v:g}" for k, v in rob["noise"].items()))
    if rob.get("delay"):
        parts.append(f"input delay {rob['delay']} sample(s)")
    if rob.get("disturbance"):
        dist = rob["disturbance"]
        u = dist.get("input", [])
        u = [float(v) for v in (u if isinstance(u, list) else [u])]  # a number: one input
        parts.append(f"input disturbance {u} from t = {dist.get('from', 0.0):g} s")
    n = len(s.cfg.points)
    return f"{n} draw{'s' * (n != 1)} ({'; '.join(parts)}; seed {rob['seed']})"


def glance(studies: Sequence[Study], summ: pd.DataFrame) -> list[str]:
    """Return the table at the head of ``robustness.md``: success rate per perturbation.

    A row per perturbation (and level and output, when there are several), a column per
    controller; each cell the share of ``ok`` draws and, if any, how many diverged.
    """
    labels = list(dict.fromkeys(summ.controller))
    many = summ.constraint.nunique() > 1 or summ.output.nunique() > 1
    lines = ["## At a glance", "",
             "Share of the draws that are `ok` (and how many diverged), per perturbation and "
             "controller; the sections below have the quantiles.", "",
             "| perturbation | " + ("level | output | " if many else "") + " | ".join(labels)
             + " |", "|---|" + ("---|---|" if many else "") + "---|" * len(labels)]
    for s in studies:
        d = summ[summ.perturbation == s.name]
        for (lev, out), g in d.groupby(["constraint", "output"], sort=False):
            cells = []
            for lb in labels:
                r = g[g.controller == lb]
                if r.empty:
                    cells.append("—")
                    continue
                r = r.iloc[0]
                div = f" ({r.n_diverged} div.)" if r.n_diverged else ""
                cells.append(f"{r.success_rate:.0%}{div}")
            lines.append(f"| {s.name} | " + (f"{lev} | {out} | " if many else "") +
                         " | ".join(cells) + " |")
    return lines + [""]


def _spreads(s: Study):
    return sorted((n, float(v)) for n, v in (s.cfg.raw["robustness"].get("params") or {}).items())


# --- figures --------------------------------------------------------------------------------
def figures(studies, results, rob: pd.DataFrame, summ: pd.DataFrame, out: Path,
            jobs: int = 1) -> dict:
    """Write the box plot and the envelope figures, in up to ``jobs`` processes.

    Returns them by name. A board of 13 perturbations has 14 figures of about 0.8 s each
    (:func:`bench.experiments.map_in_workers`).
    """
    plant = studies[0].cfg.make_plant()
    names = {c.label: c.name for s in studies for c in s.cfg.controllers}
    board = studies[0].board or ", ".join(s.name for s in studies)
    calls = [(_draw_box, rob, summ, plant, names, out / "rmse_box.png", board)]
    for s in studies:
        for b in s.cfg.levels:
            calls.append((_draw_envelope, s, results[s.name], b, out,
                          out / f"envelope_{s.name}_{b.slug}.png"))
    done = experiments.map_in_workers(_draw, calls, jobs)
    return {p.name: p for p in done}


def _draw(draw, *args) -> Path:
    """Call ``draw(*args)`` (one figure of :func:`figures`); return the file it wrote."""
    return draw(*args)


def _draw_box(rob, summ, plant, names, path: Path, board: str = "") -> Path:
    from bench import plots

    plots.save(rmse_box_figure(rob, summ, plant, names, board), path, dpi=100)
    return path


def _draw_envelope(study, results, bounds, out: Path, path: Path) -> Path:
    from bench import plots

    plots.save(envelope_figure(study, results, bounds, out), path, dpi=100)
    return path


#: Panels per row of :func:`rmse_box_figure`.
BOX_COLUMNS = 5


def rmse_box_figure(rob: pd.DataFrame, summ: pd.DataFrame, plant, names: dict | None = None,
                    board: str = ""):
    """Return the RMSE box plots: a panel per output x perturbation x level, a box per controller.

    The panels wrap into rows of :data:`BOX_COLUMNS` (a board of 15 perturbations drew one
    row 56 inches wide) and share the y axis, so that boxes compare across panels.
    Diverged and failed draws are not drawn (their RMSE says nothing): their count is in
    the box's tick label. The nominal run's RMSE is a black x. Log scale when the RMSEs
    span more than two decades.
    """
    from bench import plots
    from bench.plants.base import label as axis_label
    from bench.plants.base import units

    outputs = list(dict.fromkeys(rob.output))
    y_units = dict(zip(plant.output_names, units(plant, "output")))
    groups = list(dict.fromkeys(zip(rob.perturbation, rob.constraint)))
    labels = list(dict.fromkeys(rob.controller))
    colour = dict(zip(labels, plots.colours([plots._kind(lb, names) for lb in labels])))
    panels = [(o, per, lev) for o in outputs for per, lev in groups]
    ncol = min(BOX_COLUMNS, len(panels))
    nrow = -(-len(panels) // ncol)
    fig, axes = plots.plt.subplots(nrow, ncol, figsize=(max(8.0, (0.55 * len(labels) + 1.0)
                                                        * ncol), 3.2 * nrow + 0.8),
                                   squeeze=False, sharey=True)
    finite = []
    for ax, (o, per, lev) in zip(axes.flat, panels):
        ticks, nominal = [], []
        for x, lb in enumerate(labels, start=1):
            g = rob[(rob.perturbation == per) & (rob.constraint == lev) &
                    (rob.controller == lb) & (rob.output == o)]
            broken = int(g.outcome.isin(BROKEN).sum())
            v = g.rmse[~g.outcome.isin(BROKEN)].to_numpy(float)
            v = v[np.isfinite(v)]
            finite += list(v)
            ticks.append(lb + (f"\n{broken} div./\nfailed" if broken else ""))
            if len(v):
                bp = ax.boxplot([v], positions=[x], widths=0.6, patch_artist=True,
                                manage_ticks=False, medianprops={"color": "k"})
                bp["boxes"][0].set_facecolor(colour[lb])
                bp["boxes"][0].set_alpha(0.6)
            nom = summ[(summ.perturbation == per) & (summ.constraint == lev) &
                       (summ.controller == lb) & (summ.output == o)].nominal_rmse
            if len(nom) and np.isfinite(nom.iloc[0]):
                nominal.append((x, nom.iloc[0]))
        if nominal:
            ax.plot(*zip(*nominal), "kx", ms=7, zorder=4, label="nominal")
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels(ticks, fontsize=7)
        ax.set_xlim(0.4, len(labels) + 0.6)
        head = per + (f", {lev}" if len(set(rob.constraint)) > 1 else "")
        ax.set_title(head + (f" ({o})" if len(outputs) > 1 else ""), fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    pos_vals = [v for v in finite if v > 0]
    if pos_vals and max(pos_vals) / min(pos_vals) > 100:
        axes[0, 0].set_yscale("log")
    shared = {y_units.get(o, "") for o in outputs}
    rmse = axis_label("RMSE", next(iter(shared))) if len(shared) == 1 else "RMSE"
    for r in range(nrow):
        o = panels[min(r * ncol, len(panels) - 1)][0]
        axes[r, 0].set_ylabel(f"RMSE of {axis_label(o, y_units.get(o, ''))}" if len(outputs)
                              == 1 else rmse, fontsize=9)
    handles, names_ = axes.flat[0].get_legend_handles_labels()
    if handles:
        axes.flat[0].legend(handles[:1], names_[:1], loc="upper right", fontsize=8)
    levels = sorted(set(rob.constraint))
    fig.suptitle((f"{board}: " if board else "") + "RMSE over the draws"
                 + (f", input constraint {levels[0]}" if len(levels) == 1 else "") +
                 "\nboxes: the draws (diverged and failed ones counted under the box); "
                 "x: the nominal run", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.75 / fig.get_figheight()))
    return fig


def envelope_figure(study: Study, results: tuple, bounds, out: Path):
    """Return the envelope of y(t) at one level, per controller (columns) and output (rows).

    The min-max band over the draws shaded, their median, the nominal run and the reference.

    Draws that diverged or failed (whose series stop early, or do not exist) are left out
    of the band, and counted in the subplot's title.
    """
    from bench import plots
    from bench.plants.base import label as axis_label
    from bench.plants.base import units

    draws, nominal = results
    cfg = study.cfg
    plant = cfg.make_plant()
    labels = [c.label for c in cfg.controllers]
    colour = dict(zip(labels, plots.colours([c.name for c in cfg.controllers])))
    outs = list(plant.output_names)
    y_units = units(plant, "output")
    fig, axes = plots.plt.subplots(len(outs), len(labels), figsize=(4.2 * len(labels),
                                   3.4 * len(outs)), squeeze=False, sharex=True)
    folder, nfolder = study.folder(out), study.nominal_folder(out)
    for j, lb in enumerate(labels):
        mine = [r for r in draws if r.spec.controller.label == lb and r.spec.bounds == bounds]
        nom = next((r for r in nominal if r.spec.controller.label == lb and
                    r.spec.bounds == bounds), None)
        for i, o in enumerate(outs):
            ax = axes[i, j]
            t_ref, ys, left = None, [], 0
            for r in mine:
                c = _curves(r, folder, plant)
                if experiments.status_word(str(r.rows[i]["status"])) in BROKEN or c is None:
                    left += 1
                    continue
                if t_ref is None:
                    t_ref = np.asarray(c.t, float)
                ys.append(np.interp(t_ref, c.t, np.asarray(c.y)[:, i]))
            if len(ys) == 1:  # one draw (a delay, a disturbance): its curve, no band
                ax.plot(t_ref, ys[0], color=colour[lb], lw=1.2, label="the draw")
            elif ys:
                Y = np.vstack(ys)
                ax.fill_between(t_ref, Y.min(0), Y.max(0), color=colour[lb], alpha=0.3,
                                lw=0, label=f"draws, min to max ({len(ys)})")
                ax.plot(t_ref, np.median(Y, 0), color=colour[lb], lw=1.2,
                        label="median of the draws")
            c = _curves(nom, nfolder, plant) if nom is not None else None
            if c is not None:
                ax.plot(c.t, np.asarray(c.y)[:, i], color="k", lw=0.9, label="nominal")
            ax.axhline(cfg.reference[i], label="reference", **plots.REFERENCE_STYLE)
            ax.set_title(lb + (f" ({left} diverged/failed, not drawn)" if left else ""),
                         fontsize=9)
            ax.set_ylabel(axis_label(o, y_units[i]))
            ax.grid(alpha=0.3)
            if i == len(outs) - 1:
                ax.set_xlabel("time [s]")
            ax.legend(loc="best", fontsize=7)
    n = len(cfg.points)
    fig.suptitle(f"{study.name}: y(t) over {n} draw{'s' * (n != 1)}, input constraint "
                 f"{bounds.label}")
    fig.tight_layout()
    return fig

