"""MPC-JL's compiled step gives the Python step's u, QP iterations and check.

On both plants (the beyond configs' MPC-JL), bounded and unbounded, and with Hildreth
capped: the Python controller and the kernel (compiled, and uncompiled for the first
samples) are stepped through the states of a short closed-loop run. The compiled KKT check
is compared with :func:`bench.qp.problem.kkt_residuals` on QPs of every kind.

The steps are called uncompiled (``step.py_func``; the kernels they call are compiled and
cached): compiled from Python, a step that takes plant kernels is compiled anew in every
process. The compiled loop's agreement with the Python engine is ``tests/test_engines.py``.
"""

from __future__ import annotations

import dataclasses
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from bench.config import load
from bench.controllers.base import InputBounds
from bench.experiments import build_controller
from bench.kernels import qp as qp_kernels
from bench.kernels.base import NoCompiledForm
from bench.qp.problem import is_inaccurate, kkt_residuals
from bench.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
T_RUN, N_PY = 1.5, 5
#: Per plant: its config and bounds that make the QP's rows active in the first second.
CASES = {"flexjoint": ("beyond_flexjoint.toml", InputBounds((-0.56,), (0.56,))),
         "twolink": ("beyond_twolink.toml", InputBounds((-0.5, -0.1), (0.5, 0.1)))}


@cache
def _config(plant: str):
    return load(ROOT / "configs" / CASES[plant][0])


def _entry(plant: str, **options):
    cfg = _config(plant)
    cc = next(c for c in cfg.controllers if c.name == "mpc_jl")
    return cfg, dataclasses.replace(cc, qp_options={**cc.qp_options, **options})


@cache
def _trajectory(plant_name: str, bounded: bool):
    cfg, cc = _entry(plant_name)
    plant = cfg.make_plant()
    bounds = CASES[plant_name][1] if bounded else InputBounds.none(plant.n_u)
    return simulate(plant, build_controller(cc), bounds, cfg.reference, cfg.dt, T_RUN,
                    cfg.max_step, cfg.fl_hold, cfg.clip_step, switch_step=cfg.switch_step)


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(("plant_name", "bounded", "options"), [
    ("flexjoint", False, {}), ("flexjoint", True, {}), ("flexjoint", True, {"max_iter": 1}),
    ("twolink", False, {}), ("twolink", True, {}), ("twolink", True, {"tol": 0.5}),
], ids=["flexjoint-unbounded", "flexjoint-bounded", "flexjoint-capped", "twolink-unbounded",
        "twolink-bounded", "twolink-loose"])
def test_kernel_matches_step(plant_name, bounded, options):
    cfg, cc = _entry(plant_name, **options)
    plant = cfg.make_plant()
    bounds = CASES[plant_name][1] if bounded else InputBounds.none(plant.n_u)
    tr = _trajectory(plant_name, bounded)
    pk = plant.kernel()
    ctrl = build_controller(cc)
    ck = ctrl.kernel(plant, pk, cfg.dt, bounds, cfg.reference)  # resets ctrl, model built
    assert ck.plant_functions == ("output",) and not ck.holds_v
    py_data = None
    fns = [pk.function(n) for n in ck.plant_functions]
    r, nu = np.asarray(cfg.reference, float), plant.n_u
    out = [np.zeros(nu) for _ in range(3)] + [np.zeros(4, np.int64)]
    out_py = [np.zeros(nu) for _ in range(3)] + [np.zeros(4, np.int64)]
    swept = capped = 0
    for k in range(len(tr.t) - 1):
        if k < N_PY:  # the same function uncompiled, on a copy of the state it starts from
            if py_data is None:
                py_data = _copy(ck.data)
            assert ck.step.py_func(*fns, tr.t[k], tr.x[k], r, pk.params, py_data,
                                   *out_py) == 0
        res = ctrl.step(tr.t[k], tr.x[k], r)
        assert ck.step.py_func(*fns, tr.t[k], tr.x[k], r, pk.params, ck.data, *out) == 0
        u_cmd, u_raw, v, stats = out
        _close(u_cmd, res.u)
        _close(u_raw, res.u_raw)
        assert np.isnan(v).all()
        assert stats.tolist() == [res.qp_iterations, res.qp_converged, res.qp_failed, 0]
        assert ck.check(ck.data) == res.inaccurate()
        if k < N_PY:
            for a, b in zip(out_py, out):
                _close(a, b)
            assert ck.check.py_func(py_data) == res.inaccurate()
        swept += res.qp_iterations > 1
        capped += not res.qp_converged
    if bounded:
        assert swept + capped > 0  # the QP's rows were active, Hildreth swept
    if options.get("max_iter") == 1:
        assert capped > 0


def _copy(data):
    return tuple(_copy(d) if isinstance(d, tuple) else d.copy() for d in data)


def test_other_qp_back_end_has_no_compiled_form():
    cfg, cc = _entry("flexjoint")
    plant = cfg.make_plant()
    ctrl = build_controller(dataclasses.replace(cc, qp="osqp", qp_options={}))
    with pytest.raises(NoCompiledForm, match="hildreth"):
        ctrl.kernel(plant, plant.kernel(), cfg.dt, CASES["flexjoint"][1], cfg.reference)


def _residual_check(q, G, h, x, lam):
    return is_inaccurate(kkt_residuals(None, q, G, h, x, lam, stationarity=False))


@pytest.mark.parametrize("kind", ["exact", "perturbed", "infeasible", "negative", "nan",
                                  "empty"])
def test_kkt_check_matches_residuals(kind):
    rng = np.random.default_rng(13)
    for _ in range(50):
        n, m = 5, 0 if kind == "empty" else 4
        G, q = rng.normal(size=(m, n)), rng.normal(size=n)
        x = rng.normal(size=n)
        lam = np.abs(rng.normal(size=m)) * (rng.random(m) < 0.5)
        h = G @ x + np.where(lam > 0, 0.0, np.abs(rng.normal(size=m)))  # complementary
        if kind == "perturbed":
            h = h + rng.normal(size=m) * 10.0 ** rng.uniform(-12, -4)
        elif kind == "infeasible":
            h = h - 1e-3
        elif kind == "negative" and m:
            lam[0] = -1e-6
        elif kind == "nan" and m:
            x[rng.integers(n)] = np.nan
        want = _residual_check(q, G, h, x, lam)
        assert qp_kernels.kkt_inaccurate(q, G, h, x, lam) == want
        assert qp_kernels.kkt_inaccurate.py_func(q, G, h, x, lam) == want
