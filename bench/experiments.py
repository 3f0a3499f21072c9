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
from bench.errors import ConfigError
from bench.metrics import output_metrics
from bench.simulate import Trajectory, simulate


@dataclass(frozen=True)
class RunSpec:
    """One controller at one constraint level."""

    controller: ControllerConfig
    bounds: InputBounds

    @property
    def slug(self) -> str:
        """File-name stem of this run."""
        return f"{self.controller.label}__{self.bounds.slug}"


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


def build_controller(cc: ControllerConfig):
    """Return a new controller object for a config entry."""
    return CONTROLLERS[cc.name](params=cc.params, qp=cc.qp, qp_options=dict(cc.qp_options))


def plan(cfg: ExperimentConfig) -> list[RunSpec]:
    """Return the runs of the sweep: every controller at every constraint level."""
    return [RunSpec(c, b) for b in cfg.levels for c in cfg.controllers]


def check(cfg: ExperimentConfig) -> None:
    """Build every controller on the plant once, so that a bad setting fails before any run.

    Raises
    ------
    ConfigError
        Naming the controller entry whose settings the plant rejects.
    """
    out = Path(cfg.output)
    if out.exists() and not out.is_dir():
        raise ConfigError(cfg.source, "experiment.output", "a folder (or a path to create one "
                          "at), not an existing file", str(out))
    plant = cfg.make_plant()
    for i, cc in enumerate(cfg.controllers):
        for b in {b.label: b for b in cfg.levels}.values():
            try:
                build_controller(cc).reset(plant, cfg.dt, b)
            except ValueError as exc:
                if len(exc.args) == 3:  # (key, expected, got) from a parameter check
                    key, expected, got = exc.args
                    raise ConfigError(cfg.source, f"controller[{i}].{key}", expected,
                                      got) from None
                raise ConfigError(cfg.source, f"controller[{i}]",
                                  f"settings that fit plant {cfg.plant!r} ({exc})",
                                  show_got=False) from None
            except (TypeError, np.linalg.LinAlgError, MemoryError) as exc:
                raise ConfigError(cfg.source, f"controller[{i}]",
                                  f"settings that fit plant {cfg.plant!r} ({exc})",
                                  show_got=False) from None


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


def run_one(cfg: ExperimentConfig, spec: RunSpec, record_qp: bool = False) -> RunResult:
    """Run one closed loop and compute its metric rows; failures become a status.

    With ``record_qp`` the QPs that an MPC controller solves are kept in ``RunResult.qps``.
    """
    t0 = time.perf_counter()
    plant = cfg.make_plant()
    ctrl = build_controller(spec.controller)
    rec = _Recording(ctrl) if record_qp else None
    try:
        traj = simulate(plant, rec or ctrl, spec.bounds, cfg.reference,
                        cfg.dt, cfg.t_final, cfg.max_step, cfg.fl_hold, cfg.clip_step)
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
               "fl_hold": cfg.fl_hold, "dt": cfg.dt, "qp_cap_hits": 0, "status": status,
               "timeseries": f"timeseries/{spec.slug}.csv" if cfg.timeseries and traj else ""}
        if traj is not None and len(traj.t) > 1:
            j = min(i, plant.n_u - 1)  # the input paired with this output
            m = output_metrics(traj.t, traj.y[:, i], cfg.reference[i], traj.u_lo[:, j],
                               traj.u_hi[:, j], traj.bound_share[:, j], traj.compute_s,
                               cfg.settling_band, cfg.rise_limits, traj.clip_share[:, j])
            reasons = m.pop("reasons")
            row.update(m)
            row["qp_cap_hits"] = int(np.sum(~traj.qp_converged))
            if reasons:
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
             record_qp: bool = False) -> list[RunResult]:
    """Run ``(config, spec)`` pairs, in ``jobs`` processes when ``jobs > 1``.

    Results come back in the order of ``jobs_list`` whatever order the runs finish in.
    """
    _pin_blas_threads()
    if jobs <= 1 or len(jobs_list) <= 1:
        out = []
        for cfg, spec in jobs_list:
            res = run_one(cfg, spec, record_qp)
            out.append(res)
            if progress is not None:
                progress(spec, res)
        return out
    results: list[RunResult | None] = [None] * len(jobs_list)
    with ProcessPoolExecutor(max_workers=jobs, initializer=_pin_blas_threads) as pool:
        futures = {pool.submit(run_one, cfg, spec, record_qp): i
                   for i, (cfg, spec) in enumerate(jobs_list)}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if progress is not None:
                progress(jobs_list[i][1], results[i])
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
                  wall_s: float | None = None) -> dict[str, Path]:
    """Write ``metrics.csv``, time series, figures and metadata under the output folder."""
    from bench import plots  # plotting is imported only when writing
    from bench import results as res_io

    out = Path(out or cfg.output)
    written = {}
    plant = cfg.make_plant()
    if cfg.timeseries:
        for r in results:
            if r.trajectory is not None:
                res_io.write_timeseries(out / "timeseries" / f"{r.spec.slug}.csv",
                                        r.trajectory, plant)
    if cfg.plots:
        for b in cfg.levels:
            runs = [(r.spec.controller.label, r.trajectory) for r in results
                    if r.spec.bounds == b and r.trajectory is not None]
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
        "runs": [{"run": r.spec.slug, "status": r.status, "wall_s": r.wall_s} for r in results]})
    return written
