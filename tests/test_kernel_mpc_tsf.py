"""MPC-TSF's compiled step (bench.kernels.mpc_tsf) against the Python controller's step.

Both are stepped through the same states, those of a short Python closed loop, with the
same ``u(t_i - dt)``; the inputs, the QP sweeps and the check of the last QP must agree.

How closely they can agree: Omega and Psi come from Van Loan's block exponential, whose
error the doubling and the Cholesky solve amplify by about ``cond(Omega)``. The joint's
Takagi-Sugeno models have ``cond(Omega)`` near 30 and the two steps agree to 1e-14; the
arm's have 1.7e9, and there a relative change of 1e-16 in the exponential alone moves the
Python step's ``u`` by 1e-9 to 5e-9, so the compiled step (its own Padé exponential, its
own triangular solves) agrees to a few 1e-8 (``RTOL``).

The steps are called uncompiled (``step.py_func``; the kernels they call are compiled and
cached): compiled from Python, a step that takes plant kernels is compiled anew in every
process. The compiled loop's agreement with the Python engine is ``tests/test_engines.py``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bench.config import load
from bench.controllers.base import InputBounds
from bench.controllers.mpc_tsf import MpcTsf
from bench.experiments import build_controller
from bench.kernels.base import NoCompiledForm
from bench.simulate import simulate

#: (config, bounds, largest relative difference of u)
CASES = {
    "flexjoint-bounded": ("configs/flexjoint_caseB.toml", ((-0.56,), (0.56,)), 1e-12),
    "flexjoint-none": ("configs/flexjoint_caseB.toml", None, 1e-12),
    "twolink-bounded": ("configs/twolink_caseC.toml", ((-0.6, -0.2), (0.6, 0.2)), 2e-7),
    "twolink-none": ("configs/twolink_caseC.toml", None, 2e-7),
}
T_FINAL = 2.0  # 200 samples at dt = 0.01: the constrained ones start near t = 0
PY_SAMPLES = 3  # samples stepped through the uncompiled kernel too


def _setup(path, bounds):
    cfg = load(path)
    cc = next(c for c in cfg.controllers if c.name == "mpc_tsf")
    plant = cfg.make_plant()
    b = InputBounds.none(plant.n_u) if bounds is None else InputBounds(*bounds)
    return cfg, cc, plant, b


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_step_agrees(case):
    path, bounds, rtol = CASES[case]
    cfg, cc, plant, b = _setup(path, bounds)
    traj = simulate(plant, build_controller(cc), b, cfg.reference, cfg.dt, T_FINAL,
                    cfg.max_step, "u")
    oo = build_controller(cc)
    oo.reset(plant, cfg.dt, b)
    pk = plant.kernel()
    ck = build_controller(cc).kernel(plant, pk, cfg.dt, b, cfg.reference)
    assert ck.plant_functions == ("ts_memberships",) and not ck.holds_v
    r = np.array(cfg.reference, float)
    n_u = plant.n_u
    u_prev = ck.data[15]
    out = {name: (np.zeros(n_u), np.zeros(n_u), np.zeros(n_u), np.zeros(4, np.int64))
           for name in ("uncompiled",)}
    active = 0
    for k, x in enumerate(traj.x[:-1]):
        t = k * cfg.dt
        before = oo.u.copy()
        res = oo.step(t, x, r)
        for name, fn in (("uncompiled", ck.step.py_func),):
            u_prev[:] = before
            u_cmd, u_raw, v, stats = out[name]
            assert fn(pk.ts_memberships, t, x, r, pk.params, ck.data, u_cmd, u_raw, v,
                      stats) == 0
            np.testing.assert_allclose(u_cmd, res.u, rtol=rtol, atol=0, err_msg=f"{name} {k}")
            np.testing.assert_allclose(u_raw, res.u_raw, rtol=rtol, atol=0)
            assert np.isnan(v).all()
            assert list(stats) == [res.qp_iterations, res.qp_converged, res.qp_failed, 0]
            assert bool(ck.check(ck.data)) == res.inaccurate()
        active += res.qp_iterations > 1
    if bounds is not None:
        assert active > 10  # the QP's rows were active at some samples
    else:
        assert active == 0


def test_no_compiled_form():
    cfg, cc, plant, b = _setup("configs/flexjoint_caseB.toml", None)
    ctrl = build_controller(cc)
    ctrl.qp = "osqp"
    with pytest.raises(NoCompiledForm, match="hildreth"):
        ctrl.kernel(plant, plant.kernel(), cfg.dt, b, cfg.reference)
    ctrl = MpcTsf(replace(ctrl.params, gramian="square-root"))
    with pytest.raises(NoCompiledForm, match="van-loan"):
        ctrl.kernel(plant, plant.kernel(), cfg.dt, b, cfg.reference)
