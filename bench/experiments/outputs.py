"""The files of a finished sweep: ``metrics.csv``, its metadata and data dictionary, figures.

:func:`write_outputs` assembles them from every run's rows, in plan order, so that they do
not depend on which process finished first; :func:`write_qps` writes the QPs a recorded
run solved.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from bench.config import ExperimentConfig
from bench.experiments.folders import CURVES, RUNS_DIR, SCHEMA, TIMESERIES_SCHEMA
from bench.experiments.plan import RunResult, figure_keys


def write_qps(path: Path, qps: list[dict], cap: int = 2000) -> int:
    """Write recorded QPs to a compressed ``.npz``; at most ``cap`` of them, evenly spaced.

    ``Omega`` and its factor are stored once per distinct matrix (MPC-FL has one per run,
    MPC-TSF one per sample) and referenced by index. ``rows`` holds each QP's number of rows:
    QPs with fewer rows than the most (MPC-FL's with bounds along the horizon solves the
    first sample's rows alone when the points' contradict, and both are recorded) are padded
    to it with rows ``0 <= inf`` (``lam = 0``), which leave the QP as it was. Returns the
    number written.
    """
    from bench.results import atomic_write

    if not qps:
        return 0
    stride = max(1, -(-len(qps) // cap))
    keep = qps[::stride]
    index, mats, facs, idx = {}, [], [], []
    for r in keep:
        k = id(r["Omega"])
        if k not in index:
            index[k] = len(mats)
            mats.append(r["Omega"])
            facs.append(r["R11"])
        idx.append(index[k])
    most = max(len(r["h"]) for r in keep)

    def padded(key, fill):
        out = []
        for r in keep:
            a = np.asarray(r[key], float)
            pad = np.full((most - len(r["h"]),) + a.shape[1:], fill)
            out.append(np.concatenate((a, pad)))
        return np.array(out)

    arrays = {
        "family": np.array([r["family"] for r in keep]),
        "Omega": np.array(mats), "R11": np.array(facs), "omega_index": np.array(idx),
        "q": np.array([r["q"] for r in keep]), "G": padded("G", 0.0),
        "h": padded("h", np.inf), "x": np.array([r["x"] for r in keep]),
        "lam": padded("lam", 0.0), "rows": np.array([len(r["h"]) for r in keep]),
        "n_active": np.array([r["n_active"] for r in keep]),
        "iterations": np.array([r["iterations"] for r in keep]),
    }

    def write(p):
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    atomic_write(path, write)
    return len(keep)


def write_outputs(cfg: ExperimentConfig, results: list[RunResult], out: Path | None = None,
                  wall_s: float | None = None, timeseries: bool = True) -> dict[str, Path]:
    """Write ``metrics.csv``, time series, figures and metadata under the output folder.

    With ``timeseries=False`` the time series are taken as written already (by
    :func:`run_sweep`, as each run finished). A sweep with points draws its sweep
    figures (:func:`bench.plots.sweep_figures`) instead of one per level.
    """
    from bench import results as res_io

    out = Path(out or cfg.output)
    written = {}
    plant = cfg.make_plant()
    if cfg.timeseries and timeseries:
        for r in results:
            if r.trajectory is not None:
                res_io.write_timeseries(out / "timeseries" / f"{r.spec.slug}.csv",
                                        r.trajectory, plant, r.spec.bounds)
    for r in results:
        if r.qps:
            p = out / "qp" / f"{r.spec.slug}.npz"
            if write_qps(p, r.qps):
                written[f"qps {r.spec.slug}"] = p
    rows = [row for r in results for row in r.rows]
    written["metrics"] = out / "metrics.csv"
    frame = res_io.write_metrics(written["metrics"], rows)
    from bench import schema

    written["metrics schema"] = out / SCHEMA
    schema.write_metrics_schema(written["metrics schema"], cfg, frame=frame, plant=plant)
    if cfg.timeseries:
        written["timeseries schema"] = out / TIMESERIES_SCHEMA
        schema.write_timeseries_schema(written["timeseries schema"], cfg, plant)
        _warn_old_timeseries(out, results, [f["name"] for f in
                                            schema.timeseries_fields(plant)])
    figures = {}  # level (or sweep figure) -> "ok" or why its figure is missing
    names = {c.label: c.name for c in cfg.controllers}  # each controller's colour
    if cfg.plots and not cfg.points:
        from bench import plots  # matplotlib is imported only to draw (seconds)

        for b in cfg.levels:
            runs = [(r.spec.controller.label, _curves(r, out, plant)) for r in results
                    if r.spec.bounds == b]
            runs = [(label, c) for label, c in runs if c is not None]
            if runs:
                p = out / f"{cfg.name}__{b.slug}.png"
                title = f"{cfg.name}: {plant.name}, input constraint {b.label}"
                try:
                    plots.plot_level(p, runs, plant, b, cfg.reference, title, names)
                except Exception as exc:  # a figure is not worth the metrics: say so, go on
                    figures[b.label] = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
                    warnings.warn(f"{p}: figure not written ({figures[b.label]})",
                                  stacklevel=2)
                    continue
                figures[b.label] = "ok"
                written[f"figure {b.label}"] = p
    if cfg.plots and cfg.points and rows and figure_keys(cfg):  # draws of noise alone: none
        figures.update(_sweep_figures(cfg, rows, out, plant, written, names))
    written["metadata"] = out / "metrics.meta.json"
    res_io.write_metadata(written["metadata"], cfg.raw, {
        "resolved": cfg.resolved() | {"output": str(out)},  # --out, if it was given
        "source": str(cfg.source), "wall_time_s": wall_s,
        "engine": cfg.engine, "compiler": _compiler(),
        "runs": [{"run": r.spec.slug, "key": r.spec.key, "status": r.status,
                  "wall_s": r.wall_s, "resumed": r.trajectory is None and r.resumed,
                  "engine": _engine_of(r), "compile_s": _compile_s_of(r)}
                 for r in results], "figures": figures})
    return written


def _sweep_figures(cfg: ExperimentConfig, rows: list[dict], out: Path, plant,
                   written: dict, names: dict) -> dict[str, str]:
    """Write the sweep's figures (:func:`bench.plots.sweep_figures`) under ``out/figures``.

    Returns each figure's status (``"ok"`` or why it is missing), by its file name; a
    figure that fails is said in a warning, and the others are still written.
    """
    from bench import plots  # matplotlib is imported only to draw (seconds)

    done = {}
    title = f"{cfg.name}: {plant.name}"
    figs = plots.sweep_figures(rows, figure_keys(cfg), plant, names, title)
    while True:
        try:
            name, fig = next(figs)
        except StopIteration:
            break
        except Exception as exc:  # a figure is not worth the metrics: say so, go on
            why = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
            done["figures/sweep"] = why
            warnings.warn(f"{out / 'figures'}: sweep figures not written ({why})",
                          stacklevel=3)
            break
        try:
            plots.save(fig, out / name, dpi=100)
        except Exception as exc:  # noqa: BLE001
            done[name] = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
            warnings.warn(f"{out / name}: figure not written ({done[name]})", stacklevel=3)
            continue
        done[name] = "ok"
        written[f"figure {name}"] = out / name
    return done


def _warn_old_timeseries(out: Path, results: list[RunResult], columns: list[str]) -> None:
    """Warn when resumed runs' time series lack columns the schema lists (an older bench)."""
    import csv
    import warnings

    old = 0
    for r in results:
        if not (r.resumed and r.rows and r.rows[0].get("timeseries")):
            continue
        try:
            with open(out / r.rows[0]["timeseries"], newline="", encoding="utf-8") as fh:
                head = next(csv.reader(fh), [])
        except OSError:
            continue
        old += head != columns
    if old:
        warnings.warn(f"{old} resumed run(s) have time series from an older bench, without "
                      f"columns that timeseries.schema.json lists; --overwrite runs them "
                      f"again", stacklevel=2)


def _engine_of(r: RunResult) -> str | None:
    """Return the engine that ran ``r``: its trajectory's, or a resumed run's saved rows'."""
    if r.trajectory is not None:
        return r.trajectory.engine
    engines = {row.get("engine") for row in (r.rows or []) if isinstance(row.get("engine"), str)}
    return engines.pop() if len(engines) == 1 else None


def _compile_s_of(r: RunResult) -> float | None:
    """Return the seconds ``r``'s compiled loop took to compile or load (``None``: none)."""
    if r.trajectory is not None:
        c = r.trajectory.compile_s
        return float(c) if c is not None and math.isfinite(c) else None  # JSON has no NaN
    values = [row.get("compile_s") for row in (r.rows or [])]
    values = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return values[0] if values and not r.resumed else None


def _compiler() -> str:
    """Return the compiler of the compiled engine and its version."""
    from importlib import metadata

    # its installed version, as numba.__version__ says it, without numba's import (0.25 s
    # in a sweep's parent, which runs nothing compiled)
    return f"numba {metadata.version('numba')}"


def _curves(r: RunResult, out: Path, plant):
    """Return the curves of a run for a figure: its trajectory, or its time-series file."""
    from bench.plots import Curves

    if r.trajectory is not None:
        return r.trajectory
    path = out / "timeseries" / f"{r.spec.slug}.csv"
    saved = out / RUNS_DIR / f"{r.spec.key}{CURVES}"
    if not path.exists() and saved.exists():
        with np.load(saved) as z:
            return Curves(z["t"], z["y"], z["u"])
    if not path.exists():
        return None
    import pandas as pd

    df = pd.read_csv(path)
    u = df[list(plant.input_names)].to_numpy()[:-1]
    return Curves(df["t"].to_numpy(), df[[f"y_{s}" for s in plant.output_names]].to_numpy(), u)


