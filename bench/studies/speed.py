"""``bench speed``: MPC-FL's whole runs and steps timed on each engine, side by side.

:func:`speed` alternates the engines' runs of a config's MPC-FL, so that a machine's
changing load falls on both alike, and takes the medians of the controller's step at a
constraint level (its QP) and in a run without bounds (the closed form
``v' = -K_MPC chi``, Eq. 40: the floor the QP is to be compared with), and of the whole
closed loop.
:func:`check_speed` refuses, before any run, a config it cannot time.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bench.config import ExperimentConfig
from bench.controllers import InputBounds
from bench.experiments import build_controller, simulate_config
from bench.studies._common import _builds, _mpc_fl, _no_sweep, _within_ceiling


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
