"""LQT-FL's compiled step gives the Python step's u and v along a real trajectory.

Every form on both plants (Cases B and C), bounded and unbounded: the Python controller and
the kernel (compiled, and uncompiled for the first samples) are stepped through the states of
a short closed-loop run.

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
from bench.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
N_PY = 5
#: Per plant: its config, the bounds of the bounded runs (Case B's tightest level, the
#: arm's binding one) and the run's length [s], long enough that they bind in every form.
CASES = {"flexjoint": ("flexjoint_caseB.toml", InputBounds((-0.56,), (0.56,)), 2.0),
         "twolink": ("twolink_caseC.toml", InputBounds((-1.5, -0.3), (1.5, 0.3)), 1.0)}


@cache
def _config(plant: str):
    return load(ROOT / "configs" / CASES[plant][0])


def _entry(plant: str, form: str):
    cfg = _config(plant)
    cc = next(c for c in cfg.controllers if c.name == "lqt_fl")
    return cfg, dataclasses.replace(cc, params=dataclasses.replace(cc.params, form=form))


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("bounded", [True, False], ids=["bounded", "unbounded"])
@pytest.mark.parametrize("form", ["error", "integral", "augmented"])
@pytest.mark.parametrize("plant_name", list(CASES))
def test_kernel_matches_step(plant_name, form, bounded):
    cfg, cc = _entry(plant_name, form)
    plant = cfg.make_plant()
    bounds = CASES[plant_name][1] if bounded else InputBounds.none(plant.n_u)
    tr = simulate(plant, build_controller(cc), bounds, cfg.reference, cfg.dt, CASES[plant_name][2],
                  cfg.max_step, cfg.fl_hold, cfg.clip_step, switch_step=cfg.switch_step)
    pk = plant.kernel()
    ctrl = build_controller(cc)
    ck = ctrl.kernel(plant, pk, cfg.dt, bounds, cfg.reference)  # resets ctrl too
    py = build_controller(cc).kernel(plant, pk, cfg.dt, bounds, cfg.reference)
    assert ck.plant_functions == ("fl_state", "linearizing_law") and ck.holds_v
    fns = [pk.function(n) for n in ck.plant_functions]
    r, nu = np.asarray(cfg.reference, float), plant.n_u
    out = [np.zeros(nu) for _ in range(3)] + [np.zeros(4, np.int64)]
    out_py = [np.zeros(nu) for _ in range(3)] + [np.zeros(4, np.int64)]
    saturated = 0
    for k in range(len(tr.t) - 1):
        res = ctrl.step(tr.t[k], tr.x[k], r)
        assert ck.step.py_func(*fns, tr.t[k], tr.x[k], r, pk.params, ck.data, *out) == 0
        u_cmd, u_raw, v, stats = out
        _close(u_cmd, res.u)
        _close(u_raw, res.u_raw)
        _close(v, res.v)
        assert stats.tolist() == [0, 1, 0, 0]
        saturated += bool(np.any(u_cmd != u_raw))
        if k < N_PY:  # the same function uncompiled
            assert ck.step.py_func(*fns, tr.t[k], tr.x[k], r, pk.params, py.data,
                                   *out_py) == 0
            for a, b in zip(out_py[:3], out[:3]):
                _close(a, b)
    assert saturated > 0 if bounded else saturated == 0
