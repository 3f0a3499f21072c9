"""From a resolved config to a sweep of closed-loop runs, result rows and files.

A run is one controller at one constraint level. Runs are independent; each
builds its own plant and controller. A run that diverges, or whose controller
fails, is data: its rows carry the status and the sweep goes on.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.config import ControllerConfig, ExperimentConfig
from bench.controllers import CONTROLLERS, InputBounds
from bench.errors import BenchError, ConfigError
from bench.metrics import output_metrics
from bench.simulate import Trajectory, simulate


@dataclass(frozen=True)
class RunSpec:
    """One controller at one constraint level (at one sweep point, if the config has any).

    ``point`` is the sweep point, ``((key, value), ...)``, and ``key`` the run key (see
    :mod:`bench.sweep`), filled in by :func:`plan_runs`.
    """

    controller: ControllerConfig
    bounds: InputBounds
    point: tuple = ()
    key: str = ""

    @property
    def slug(self) -> str:
        """File-name stem of this run, with its run key when it has one."""
        stem = f"{self.controller.label}__{self.bounds.slug}"
        return f"{stem}__{self.key}" if self.key else stem


@dataclass
class RunResult:
    """A finished run: its trajectory (if it got one), its metric rows and wall time."""

    spec: RunSpec
    trajectory: Trajectory | None
    rows: list[dict] = field(default_factory=list)
    status: str = "ok"
    wall_s: float = 0.0
    traceback: str = ""
    qps: list | None = None
    resumed: bool = False  # read back from a saved run (``--resume``), not run now


def build_controller(cc: ControllerConfig):
    """Return a new controller object for a config entry."""
    return CONTROLLERS[cc.name](params=cc.params, qp=cc.qp, qp_options=dict(cc.qp_options))


def plan(cfg: ExperimentConfig) -> list[RunSpec]:
    """Return the runs of one config: every controller at every constraint level."""
    return [RunSpec(c, b) for b in cfg.levels for c in cfg.controllers]


def plan_runs(cfg: ExperimentConfig) -> list[tuple[ExperimentConfig, RunSpec]]:
    """Return every run of the config, sweep points included, each with its run key.

    Without a ``[sweep]`` the runs are those of :func:`plan`; with one, every controller at
    every level at every point, point by point. A run's point keeps only the sweep keys
    that apply to it (its own controller's and the plant's), and a run met again at a
    later point (a controller the sweep does not vary) is the same run, with the same
    key, and is run once.
    """
    from bench import sweep

    out, seen = [], set()
    for point, c in (cfg.points or (((), cfg),)):
        resolved = c.resolved()
        for spec in plan(c):
            key = sweep.run_key(resolved, spec.controller.label, spec.bounds.label)
            if key in seen:
                continue
            seen.add(key)
            own = tuple((k, v) for k, v in point
                        if str(k).split(".", 1)[0] in ("plant", spec.controller.label))
            out.append((c, RunSpec(spec.controller, spec.bounds, own, key)))
    return out


def check(cfg: ExperimentConfig, out: Path | None = None,
          progress: Callable[[int, int], None] | None = None) -> None:
    """Build every controller on the plant once, so that a bad setting fails before any run.

    With a sweep, every point's controllers are built too (each distinct one once), and a
    failure names the sweep key that set the value; ``progress(done, total)`` is called as
    each point is checked.

    Raises
    ------
    ConfigError
        Naming the controller entry (or sweep key) whose settings the plant rejects, or an
        output path (``out``, that is ``--out``, else ``experiment.output``) in a file.
    """
    key = "experiment.output" if out is None else "--out"
    out = Path(out or cfg.output)
    for p in (out, *out.parents):
        if p.exists() and not p.is_dir():
            where = "an existing file" if p == out else f"inside the existing file {p}"
            raise ConfigError(cfg.source, key, "a folder (or a path to create one at), "
                              f"not {where}", str(out))
        if p.exists():
            break
    seen: set[str] = set()
    _check_point(cfg, None, None, seen)
    for j, ((_, c), (where, keys)) in enumerate(zip(cfg.points, cfg.point_keys)):
        _check_point(c, where, keys, seen)
        if progress is not None:
            progress(j + 1, len(cfg.points))


def _check_point(cfg: ExperimentConfig, where: str | None, keys: dict | None,
                 seen: set[str]) -> None:
    """Build each controller of one point on its plant, skipping those built before."""
    from bench import sweep

    plant = cfg.make_plant()
    for i, cc in enumerate(cfg.controllers):
        sig = repr((cfg.plant_params, cc))
        if sig in seen:
            continue
        seen.add(sig)
        for b in {b.label: b for b in cfg.levels}.values():
            try:
                build_controller(cc).reset(plant, cfg.dt, b)
            except (ValueError, TypeError, np.linalg.LinAlgError, MemoryError) as exc:
                key, expected, got, show = f"controller[{i}]", \
                    f"settings that fit plant {cfg.plant!r} ({exc})", None, False
                if isinstance(exc, ValueError) and len(exc.args) == 3:
                    k, expected, got = exc.args  # (key, expected, got) from a parameter check
                    key, show = f"controller[{i}].{k}", True
                if keys:
                    skey = sweep.sweep_key_of(key, keys) or next(
                        (v for p, v in keys.items() if p.startswith(f"controller[{i}].")
                         or p.startswith("plant.")), None)
                    if skey is not None:
                        key = f"{where}.{skey}"
                raise ConfigError(cfg.source, key, expected, got, show_got=show) from None


class _Recording:
    """Wraps a controller so that its Laguerre MPC records every QP it solves."""

    def __init__(self, ctrl):
        self.ctrl, self.qps = ctrl, []
        self.name = ctrl.name

    def reset(self, plant, dt, bounds):
        self.ctrl.reset(plant, dt, bounds)
        mpc = getattr(self.ctrl, "mpc", None)
        if mpc is not None:
            mpc.recorder = self.qps

    def step(self, t, x, r):
        return self.ctrl.step(t, x, r)


def simulate_config(cfg: ExperimentConfig, plant, controller, bounds) -> Trajectory:
    """Run one closed loop with the config's reference, sampling and integration settings."""
    return simulate(plant, controller, bounds, cfg.reference, cfg.dt, cfg.t_final,
                    cfg.max_step, cfg.fl_hold, cfg.clip_step, cfg.state_limit,
                    cfg.switch_step)


def run_one(cfg: ExperimentConfig, spec: RunSpec, record_qp: bool = False) -> RunResult:
    """Run one closed loop and compute its metric rows; failures become a status.

    With ``record_qp`` the QPs that an MPC controller solves are kept in ``RunResult.qps``.
    """
    t0 = time.perf_counter()
    plant = cfg.make_plant()
    ctrl = build_controller(spec.controller)
    rec = _Recording(ctrl) if record_qp else None
    try:
        traj = simulate_config(cfg, plant, rec or ctrl, spec.bounds)
    except Exception as exc:  # the sweep boundary: record and go on
        msg = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
        res = RunResult(spec, None, status=msg, wall_s=time.perf_counter() - t0)
        res.rows = _rows(cfg, spec, plant, None, msg)
        res.traceback = traceback.format_exc()
        return res
    wall = time.perf_counter() - t0
    return RunResult(spec, traj, _rows(cfg, spec, plant, traj, traj.status), traj.status, wall,
                     qps=rec.qps if rec is not None else None)


def _rows(cfg, spec, plant, traj, status) -> list[dict]:
    rows = []
    for i, out in enumerate(plant.output_names):
        row = {"experiment": cfg.name, "plant": cfg.plant, "controller": spec.controller.label,
               "qp": spec.controller.qp, "constraint": spec.bounds.label, "output": out,
               "fl_hold": cfg.fl_hold, "dt": cfg.dt, "qp_failures": 0, "qp_max_iter_hits": 0,
               "fallbacks": 0, "status": status, "run_key": spec.key,
               "timeseries": f"timeseries/{spec.slug}.csv" if cfg.timeseries and traj else ""}
        row.update(dict(spec.point))
        if traj is not None:
            row["diverged_at_s"] = traj.diverged_at
        if traj is not None and len(traj.t) > 1:
            j = min(i, plant.n_u - 1)  # the input paired with this output
            m = output_metrics(traj.t, traj.y[:, i], cfg.reference[i], traj.u_lo[:, j],
                               traj.u_hi[:, j], traj.bound_share[:, j], traj.compute_s,
                               cfg.settling_band, cfg.rise_limits, traj.clip_share[:, j])
            reasons = m.pop("reasons")
            row.update(m)
            row["qp_failures"] = int(np.sum(traj.qp_failed))
            row["qp_max_iter_hits"] = int(np.sum(~traj.qp_converged & ~traj.qp_failed))
            row["fallbacks"] = int(np.sum(traj.fallback))
            if reasons and status == "ok":
                row["status"] = f"{status}: {'; '.join(reasons)}"
        rows.append(row)
    return rows


def _pin_blas_threads() -> None:
    """Limit every BLAS library loaded in this process to one thread.

    The matrices here are at most 20 x 20; extra BLAS threads only spin, and with
    several processes they fight over the cores (a 2-core run of 20 runs took four
    times longer with the default two OpenBLAS threads per process).
    """
    from threadpoolctl import threadpool_limits

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    threadpool_limits(1)


def run_many(jobs_list: Sequence[tuple[ExperimentConfig, RunSpec]], jobs: int = 1,
             progress: Callable[[RunSpec, RunResult], None] | None = None,
             record_qp: bool = False, scheduler: str | None = None) -> list[RunResult]:
    """Run ``(config, spec)`` pairs, in ``jobs`` processes when ``jobs > 1``.

    With ``scheduler`` (a Dask scheduler address) the runs go to that Dask cluster
    instead, and ``jobs`` is ignored. ``progress(spec, result)`` is called in this
    process as each run finishes. Results come back in the order of ``jobs_list``
    whatever order the runs finish in.
    """
    _pin_blas_threads()
    if scheduler is not None:
        from bench.distributed import run_on_cluster

        return run_on_cluster(jobs_list, scheduler, progress, record_qp)
    if jobs <= 1 or len(jobs_list) <= 1:
        out = []
        for cfg, spec in jobs_list:
            res = run_one(cfg, spec, record_qp)
            out.append(res)
            if progress is not None:
                progress(spec, res)
        return out
    results: list[RunResult | None] = [None] * len(jobs_list)
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=_pin_blas_threads)
    try:
        futures = {pool.submit(run_one, cfg, spec, record_qp): i
                   for i, (cfg, spec) in enumerate(jobs_list)}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if progress is not None:
                progress(jobs_list[i][1], results[i])
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def run_experiment(cfg: ExperimentConfig,
                   progress: Callable[[RunSpec, RunResult], None] | None = None,
                   jobs: int = 1, record_qp: bool = False) -> list[RunResult]:
    """Run the whole sweep, calling ``progress`` after each run."""
    return run_many([(cfg, spec) for spec in plan(cfg)], jobs, progress, record_qp)


def write_qps(path: Path, qps: list[dict], cap: int = 2000) -> int:
    """Write recorded QPs to a compressed ``.npz``; at most ``cap`` of them, evenly spaced.

    ``Omega`` and its factor are stored once per distinct matrix (MPC-FL has one per run,
    MPC-TSF one per sample) and referenced by index. Returns the number written.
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
    arrays = {
        "family": np.array([r["family"] for r in keep]),
        "Omega": np.array(mats), "R11": np.array(facs), "omega_index": np.array(idx),
        "q": np.array([r["q"] for r in keep]), "G": np.array([r["G"] for r in keep]),
        "h": np.array([r["h"] for r in keep]), "x": np.array([r["x"] for r in keep]),
        "lam": np.array([r["lam"] for r in keep]),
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
    :func:`run_sweep`, as each run finished). A sweep with points draws no figures.
    """
    from bench import plots  # plotting is imported only when writing
    from bench import results as res_io

    out = Path(out or cfg.output)
    written = {}
    plant = cfg.make_plant()
    if cfg.timeseries and timeseries:
        for r in results:
            if r.trajectory is not None:
                res_io.write_timeseries(out / "timeseries" / f"{r.spec.slug}.csv",
                                        r.trajectory, plant)
    if cfg.plots and not cfg.points:
        for b in cfg.levels:
            runs = [(r.spec.controller.label, _curves(r, out, plant)) for r in results
                    if r.spec.bounds == b]
            runs = [(label, c) for label, c in runs if c is not None]
            if runs:
                p = out / f"{cfg.name}__{b.slug}.png"
                title = f"{cfg.name}: {plant.name}, input constraint {b.label}"
                plots.plot_level(p, runs, plant, b, cfg.reference, title)
                written[f"figure {b.label}"] = p
    for r in results:
        if r.qps:
            p = out / "qp" / f"{r.spec.slug}.npz"
            if write_qps(p, r.qps):
                written[f"qps {r.spec.slug}"] = p
    rows = [row for r in results for row in r.rows]
    written["metrics"] = out / "metrics.csv"
    res_io.write_metrics(written["metrics"], rows)
    written["metadata"] = out / "metrics.meta.json"
    res_io.write_metadata(written["metadata"], cfg.raw, {
        "resolved": cfg.resolved(),
        "source": str(cfg.source), "wall_time_s": wall_s,
        "runs": [{"run": r.spec.slug, "key": r.spec.key, "status": r.status,
                  "wall_s": r.wall_s, "resumed": r.trajectory is None and r.resumed}
                 for r in results]})
    return written


def _curves(r: RunResult, out: Path, plant):
    """Return the curves of a run for a figure: its trajectory, or its time-series file."""
    from bench.plots import Curves

    if r.trajectory is not None:
        return r.trajectory
    path = out / "timeseries" / f"{r.spec.slug}.csv"
    if not path.exists():
        return None
    import pandas as pd

    df = pd.read_csv(path)
    u = df[list(plant.input_names)].to_numpy()[:-1]
    return Curves(df["t"].to_numpy(), df[[f"y_{s}" for s in plant.output_names]].to_numpy(), u)


# --- sweeps that survive: per-run files, resume, and a guard on the output folder ------------
#: The folder, under the output, with one file per finished run, named by its run key.
RUNS_DIR = "runs"
#: The file that says which config the folder's results come from.
STAMP = "sweep.json"


def config_hash(cfg: ExperimentConfig, pairs: Sequence) -> str:
    """Return a hash of the resolved settings of every run (``pairs = plan_runs(cfg)``)."""
    import hashlib
    import json

    keys = [spec.key for _, spec in pairs]
    return hashlib.sha256(json.dumps([cfg.name, keys]).encode()).hexdigest()[:16]


def guard_output(cfg: ExperimentConfig, out: Path, resume: bool, overwrite: bool,
                 config: str) -> None:
    """Refuse to write over results of another config unless told to.

    ``config`` is the config's :func:`config_hash`.

    Raises
    ------
    ConfigError
        When ``out`` holds results whose stamp names other settings (or results with
        no stamp), and neither ``resume`` nor ``overwrite`` is set.
    """
    import json

    if resume or overwrite or not out.is_dir():
        return
    stamp = out / STAMP
    if stamp.exists():
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("config") == config:
            return
        what = f"those of {old.get('source', 'another config')} with other settings"
    elif (out / "metrics.csv").exists():
        what = "results without a stamp"
    else:
        return
    raise ConfigError(cfg.source, "experiment.output", f"a folder without another config's "
                      f"results ({out} holds {what}; pass --resume to reuse the runs that "
                      f"match, --overwrite to replace them, or another --out)", show_got=False)


def _clean_partials(out: Path) -> None:
    """Remove temporary files that a killed writer left (``.<name>.*.tmp``)."""
    for p in out.rglob(".*.tmp"):
        p.unlink(missing_ok=True)


def _save_run(out: Path, cfg: ExperimentConfig, res: RunResult, plant) -> None:
    """Write a finished run's time series (if configured), then its rows.

    The rows last, so that a run counts as done only when all its files are in place.
    """
    import json

    from bench import results as res_io

    if cfg.timeseries and res.trajectory is not None:
        res_io.write_timeseries(out / "timeseries" / f"{res.spec.slug}.csv", res.trajectory,
                                plant)
    record = {"key": res.spec.key, "run": res.spec.slug, "status": res.status,
              "wall_s": res.wall_s, "rows": res.rows,
              "has_timeseries": bool(cfg.timeseries and res.trajectory is not None)}
    res_io.atomic_write(out / RUNS_DIR / f"{res.spec.key}.json",
                        lambda p: p.write_text(json.dumps(record, default=float)))


def _load_run(out: Path, cfg: ExperimentConfig, spec: RunSpec, plant) -> RunResult | None:
    """Return the saved result of a run, or ``None`` if it has none (or a damaged one).

    What the run key does not cover (the experiment's name, the file names, the sweep
    columns) is taken from the current config, as a fresh run would write it; a run whose
    time series the config wants but which has none is not done.
    """
    import json

    path = out / RUNS_DIR / f"{spec.key}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if record.get("key") != spec.key or not isinstance(record.get("rows"), list):
        return None
    ts = out / "timeseries" / f"{spec.slug}.csv"
    if cfg.timeseries and record.get("has_timeseries") and not ts.exists():
        return None
    from bench.results import METRIC_COLUMNS

    fresh = _rows(cfg, spec, plant, None, "ok")
    rows = []
    for old, new in zip(record["rows"], fresh):
        # the fresh row, with the saved run's metrics and results over it (a result it
        # lacks, from a column added since, keeps the fresh default)
        row = new | {k: v for k, v in old.items()
                     if k in METRIC_COLUMNS and (k not in new or k in _RESULT_KEYS)}
        row["timeseries"] = f"timeseries/{spec.slug}.csv" if cfg.timeseries and \
            record.get("has_timeseries") else ""
        rows.append(row)
    return RunResult(spec, None, rows, record.get("status", "ok"),
                     float(record.get("wall_s", 0.0)), resumed=True)


#: Row entries that are results of the run (kept from a saved run on resume); the others
#: (names, labels, sweep values) are rebuilt from the current config.
_RESULT_KEYS = frozenset({"status", "qp_failures", "qp_max_iter_hits", "fallbacks",
                          "diverged_at_s", "timeseries"})


def run_sweep(cfg: ExperimentConfig, out: Path | None = None, jobs: int = 1,
              scheduler: str | None = None, resume: bool = False, overwrite: bool = False,
              progress: Callable[[RunSpec, RunResult], None] | None = None,
              record_qp: bool = False) -> tuple[list[RunResult], dict[str, Path]]:
    """Run every run of ``cfg`` (sweep points included) and write all its results.

    Each finished run is saved at once under ``<out>/runs/<key>.json`` (and its time
    series), atomically; ``metrics.csv`` is assembled from all runs at the end, in plan
    order, so that it does not depend on which process finished first. With ``resume``
    the runs that already have a saved result are not run again.
    """
    import json
    import shutil
    import time as _time

    from bench import results as res_io

    out = Path(out or cfg.output)
    pairs = plan_runs(cfg)
    chash = config_hash(cfg, pairs)
    guard_output(cfg, out, resume, overwrite, chash)
    if overwrite and not resume and (out / STAMP).exists():
        # the old results go: a new run must not pick up any of them
        for sub in (RUNS_DIR, "timeseries", "qp"):
            shutil.rmtree(out / sub, ignore_errors=True)
        for p in out.glob("*.png"):
            p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(cfg.source, "experiment.output", "a folder that can be made",
                          f"{out} ({exc.strerror})") from None
    _clean_partials(out)
    new_stamp = not (out / STAMP).exists()
    res_io.atomic_write(out / STAMP, lambda p: p.write_text(json.dumps(
        {"config": chash, "source": str(cfg.source), "name": cfg.name}) + "\n"))
    # names and sizes only: every sweep point has the same kind of plant
    plant = cfg.make_plant()
    done = {}
    if resume:
        for c, spec in pairs:
            r = _load_run(out, c, spec, plant)
            if r is not None:
                done[spec.key] = r
    todo = [(c, s) for c, s in pairs if s.key not in done]
    by_key = {s.key: c for c, s in pairs}

    def finished(spec, res):
        _save_run(out, by_key[spec.key], res, plant)
        if progress is not None:
            progress(spec, res)

    t0 = _time.perf_counter()
    try:
        ran = run_many(todo, jobs, finished, record_qp, scheduler)
    except BenchError:  # nothing ran (e.g. no scheduler there): leave no stamp behind
        if new_stamp and not any((out / RUNS_DIR).glob("*.json")):
            (out / STAMP).unlink(missing_ok=True)
        raise
    wall = _time.perf_counter() - t0
    new = {s.key: r for (_, s), r in zip(todo, ran)}
    results = [done.get(s.key) or new[s.key] for _, s in pairs]
    written = write_outputs(cfg, results, out, wall, timeseries=False)
    return results, written
