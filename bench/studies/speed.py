"""Measurements behind the README's numbers: controller speed and the FL hold choice.

``speed`` replays the states of a recorded constrained run through three
things, interleaved sample by sample in one process so that they see the same
inputs and the same machine load:

1. the MPC-FL step with its constraints (v-bounds, Hildreth's QP);
2. the MPC-FL step without constraints, by the closed form ``v' = -K_MPC chi``
   (Eq. 40): the floor the QP is to be compared with;
3. the bare matrix-vector product ``K_MPC chi``.

``hold_study`` runs MPC-FL with the FL law realised both ways between samples
(``fl_hold = "u"`` and ``"v"``, see :mod:`bench.simulate`) at several control
intervals, and measures how far the Brunovsky state drifts from the linear
chain the MPC assumes over one interval.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import scipy.linalg as sla

from bench.config import ExperimentConfig, intervals
from bench.controllers import InputBounds
from bench.controllers.feedback_linearization import brunovsky
from bench.errors import ConfigError
from bench.experiments import (
    RunSpec,
    _check_point,
    _rows,
    build_controller,
    most_serious,
    simulate_config,
)
from bench.metrics import output_metrics


def _mpc_fl(cfg: ExperimentConfig):
    for cc in cfg.controllers:
        if cc.name == "mpc_fl":
            return cc
    raise ConfigError(cfg.source, "controller", "an mpc_fl controller to study",
                      [c.name for c in cfg.controllers])


def _builds(cfg: ExperimentConfig) -> None:
    """Build the config's controllers on its plant at each level, as ``bench run`` does.

    Sweep points too (a config ``bench run`` refuses is refused here), but not the output
    folder, which the studies do not write.
    """
    seen: set[str] = set()
    _check_point(cfg, None, None, seen)
    for (_, c), (where, keys) in zip(cfg.points, cfg.point_keys):
        _check_point(c, where, keys, seen)


def check_hold_study(cfg: ExperimentConfig, dts, holds=("u", "v")) -> None:
    """Refuse, before any run, control intervals the hold study cannot use.

    Each must be a positive finite number and ``t_final`` a whole number (one or more) of
    it, as of the config's own ``dt``; all runs together must be within the ceiling on
    work of ``bench run`` (:mod:`bench.workload`; an interval of 1e-300 s would be 1e302
    samples).

    Raises
    ------
    ConfigError
        Naming ``--dt``, or the config's ``controller`` when it has no mpc_fl, or the
        controller entry whose settings the plant rejects.
    """
    _mpc_fl(cfg)
    _builds(cfg)
    _no_sweep(cfg, "hold-study")
    for j, dt in enumerate(dts):
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError("--dt", "", "positive finite control intervals [s]", dt)
        if dt in dts[:j]:
            raise ConfigError("--dt", "", "control intervals given once each (the same runs "
                              "twice would be two rows of one result)", dt)
        try:
            intervals(cfg.t_final, dt)
        except ValueError as exc:
            raise ConfigError("--dt", "", f"control intervals of which t_final = "
                              f"{cfg.t_final:g} s of {cfg.source} is a whole number "
                              f"({exc.args[1]})", dt) from None
    runs = len(cfg.levels) * len(holds)
    _within_ceiling([(runs, dataclasses.replace(cfg, dt=dt, max_step=min(cfg.max_step, dt)))
                     for dt in dts], "--dt", list(dts))


def _within_ceiling(parts, option: str, value) -> None:
    """Refuse ``(runs, config)`` parts whose samples or RK4 sub-steps pass the ceiling.

    Raises
    ------
    ConfigError
        Naming ``option``, with the totals.
    """
    from bench import workload

    samples = substeps = 0
    for runs, c in parts:
        w = workload.estimate(dataclasses.replace(c, raw={}, points=()))
        samples += runs * w.samples_per_run
        substeps += runs * w.samples_per_run * w.substeps_per_sample_max
    if samples > workload.MAX_SAMPLES or substeps > workload.MAX_SUBSTEPS:
        raise ConfigError(option, "", f"a study of at most {workload.MAX_SAMPLES:.3g} samples "
                          f"and {workload.MAX_SUBSTEPS:.3g} RK4 sub-steps in all (the ceiling "
                          f"of bench run), not {samples:.3g} samples and {substeps:.3g} "
                          "sub-steps", value)


def check_speed(cfg: ExperimentConfig, repeats: int = 3) -> None:
    """Refuse, before any run, a config :func:`speed` cannot time.

    Its ``repeats`` whole runs at every level, and the run of each level whose steps are
    timed, must be within the ceiling on work of ``bench run`` (:mod:`bench.workload`).

    Raises
    ------
    ConfigError
        Naming the config's ``controller`` when it has no mpc_fl, or the controller entry
        whose settings the plant rejects; ``--repeats`` past the ceiling.
    """
    _mpc_fl(cfg)
    _builds(cfg)
    _no_sweep(cfg, "speed")
    _within_ceiling([((repeats + 1) * len(cfg.levels), cfg)], "--repeats", repeats)


def _no_sweep(cfg: ExperimentConfig, verb: str) -> None:
    """Refuse a config with a ``[sweep]``: the study runs the config's own settings only."""
    if cfg.points:
        raise ConfigError(cfg.source, "sweep", f"a config without [sweep] (bench {verb} runs "
                          "the config's own settings, which no sweep point is; run one "
                          "point's settings as a config of its own)", show_got=False)


def speed(cfg: ExperimentConfig, bounds: InputBounds, repeats: int = 3,
          engines: tuple[str, ...] = ("compiled", "python")) -> dict:
    """Time MPC-FL's whole runs and steps on each engine, side by side.

    The engines' runs alternate (``repeats`` each), so that a machine's changing load
    falls on both alike. Per engine the medians are of the controller's step as the loop
    times it (:mod:`bench.engine.loop`): ``step_qp_us`` at ``bounds``, ``step_closed_form_us``
    in a run without bounds (Eq. 40: the same step without its QP), and ``run_wall_s`` of
    the whole closed loop, integration included (``Trajectory.loop_s``: the controller's
    set-up and the compiler not counted).

    Returns
    -------
    dict
        ``samples``, ``active_share`` (share of samples with an active constraint),
        ``timer_floor_us`` (an empty step timed as the compiled loop times one), and per
        engine ``{"run_wall_s", "step_qp_us", "step_closed_form_us", "compile_s"}``; the
        compile time is the first run's (compiling, or loading from the disk cache).
    """
    from bench.engine.loop import timer_floor_ns

    cc = _mpc_fl(cfg)
    plant = cfg.make_plant()
    none = InputBounds.none(plant.n_u)
    per = {e: {"walls": [], "qp": [], "cf": [], "compile_s": None} for e in engines}
    traj = None
    for _ in range(repeats):
        for e in engines:
            c = dataclasses.replace(cfg, engine=e)
            traj = simulate_config(c, cfg.make_plant(), build_controller(cc), bounds)
            d = per[e]
            if d["compile_s"] is None:
                d["compile_s"] = traj.compile_s
            d["walls"].append(traj.loop_s)
            d["qp"].append(np.median(traj.compute_s))
            free = simulate_config(c, cfg.make_plant(), build_controller(cc), none)
            d["cf"].append(np.median(free.compute_s))
    out = {"samples": len(traj.u), "active_share": float(np.mean(traj.qp_iterations > 1)),
           "timer_floor_us": float(timer_floor_ns(20001)) / 1e3}
    for e, d in per.items():
        out[e] = {"run_wall_s": float(np.median(d["walls"])),
                  "step_qp_us": float(np.median(d["qp"])) * 1e6,
                  "step_closed_form_us": float(np.median(d["cf"])) * 1e6,
                  "compile_s": float(d["compile_s"])}
    return out


def chain_drift(traj, plant, dt: float) -> float:
    """Return the largest one-interval error of ``z`` against the linear chain.

    ``z(t_{k+1})`` is compared with ``expm(A dt) z(t_k) + int_0^dt expm(A s) B ds v_k``,
    what the MPC's model predicts for ``v`` held; the error is scaled by the size
    of ``z`` over the run, so that 1e-3 means 0.1 % of its range.
    """
    A, B, _ = brunovsky(plant.relative_degrees)
    n, m = B.shape
    E = sla.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    Ad, Bd = E[:n, :n], E[:n, n:]
    Z = np.array([plant.fl_state(x) for x in traj.x])
    V = traj.v
    pred = Z[:-1] @ Ad.T + V @ Bd.T
    scale = np.maximum(np.abs(Z).max(axis=0), 1e-12)
    return float(np.max(np.abs(Z[1:] - pred) / scale))


def hold_study(cfg: ExperimentConfig, dts=(0.01, 0.005, 0.001),
               holds=("u", "v")) -> list[dict]:
    """Run MPC-FL for each ``(dt, fl_hold)`` at every constraint level of ``cfg``.

    Raises
    ------
    ConfigError
        Before any run, as :func:`check_hold_study`.
    """
    check_hold_study(cfg, dts)
    cc = _mpc_fl(cfg)
    rows = []
    for bounds in cfg.levels:
        for dt in dts:
            for hold in holds:
                c = dataclasses.replace(cfg, dt=dt, fl_hold=hold,
                                        max_step=min(cfg.max_step, dt))
                plant = c.make_plant()
                t0 = time.perf_counter()
                tr = simulate_config(c, plant, build_controller(cc), bounds)
                wall = time.perf_counter() - t0
                m = output_metrics(tr.t, tr.y[:, 0], c.reference[0], tr.u_lo[:, 0],
                                   tr.u_hi[:, 0], tr.bound_share[:, 0], tr.compute_s,
                                   c.settling_band, c.rise_limits)
                # the status of bench run's rows, the most serious over the outputs
                statuses = [r["status"] for r in _rows(c, RunSpec(cc, bounds), plant, tr,
                                                        tr.status)]
                rows.append({"constraint": bounds.label, "dt": dt, "fl_hold": hold,
                             "status": most_serious(statuses),
                             "rise_time_s": m["rise_time_s"],
                             "settling_time_s": m["settling_time_s"],
                             "overshoot": m["overshoot"], "u_min": m["u_min"],
                             "u_max": m["u_max"], "rmse": m["rmse"], "y_final": m["y_final"],
                             "chain_drift": chain_drift(tr, plant, dt), "wall_s": wall})
    return rows
