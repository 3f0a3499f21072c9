"""``bench hold-study``: the FL law held as ``u`` or as ``v`` between samples.

:func:`hold_study` runs MPC-FL with the FL law realised both ways between samples
(``fl_hold = "u"`` and ``"v"``, see :mod:`bench.simulate`) at several control intervals,
and measures how far the Brunovsky state drifts from the linear chain the MPC assumes over
one interval (:func:`chain_drift`). :func:`check_hold_study` refuses, before any run,
control intervals it cannot use.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import scipy.linalg as sla

from bench.config import ExperimentConfig, intervals
from bench.controllers.feedback_linearization import brunovsky
from bench.errors import ConfigError
from bench.experiments import RunSpec, build_controller, most_serious, simulate_config
from bench.experiments.runs import _rows
from bench.metrics import output_metrics
from bench.studies._common import _builds, _mpc_fl, _no_sweep, _within_ceiling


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
