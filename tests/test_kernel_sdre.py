"""SDRE's compiled step gives the Python step's inputs along real closed loops.

The plants' ``sdc_error`` kernels are checked bit for bit against the methods; the
controller kernel (compiled, and ``.py_func`` on a stretch) is stepped beside a fresh
:class:`~bench.controllers.sdre.Sdre` on the states of a Python-engine run of each paper
plant, bounded and unbounded.

The steps are called uncompiled (``step.py_func``; the kernels they call are compiled and
cached): compiled from Python, a step that takes plant kernels is compiled anew in every
process. The compiled loop's agreement with the Python engine is ``tests/test_engines.py``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench import config, experiments
from bench.controllers.base import InputBounds
from bench.controllers.sdre import Sdre, SdreParams
from bench.kernels.base import NoCompiledForm
from bench.plants.flexjoint import FlexJoint, FlexJointParams
from bench.plants.twolink import TwoLink, TwoLinkParams
from bench.simulate import simulate

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
T_RUN = 2.0  # [s] of each run: the transient, where the bounds are met
N_PY = 10  # samples stepped with the uncompiled kernel as well


def _states(rng, n):
    """States near and away from rest, one exactly at the reference's angle."""
    X = rng.uniform(-2.0, 2.0, (n, 4))
    X[0] = [0.6, 0.0, 0.6, 0.0]
    X[1] = [0.6 + 1e-9, 0.3, 0.2, -0.1]  # e1 inside sinc's series branch
    return X


@pytest.mark.parametrize("plant", [FlexJoint(), FlexJoint(FlexJointParams(J=2.5, M=0.7)),
                                   TwoLink(), TwoLink(TwoLinkParams(coriolis="textbook"))],
                         ids=["flexjoint", "flexjoint-J2.5", "twolink", "twolink-textbook"])
def test_sdc_error_kernel_is_the_method_bit_for_bit(plant):
    pk = plant.kernel()
    x_ref, u_ref = plant.equilibrium(np.full(plant.n_y, 0.6))
    A, B = np.full((4, 4), np.nan), np.full((4, plant.n_u), np.nan)
    for x in _states(np.random.default_rng(1), 40):
        A0, B0 = plant.sdc_error(x, x_ref, u_ref)
        for fn in (pk.sdc_error, pk.sdc_error.py_func):
            fn(x, x_ref, u_ref, pk.params, A, B)
            assert np.array_equal(A, A0) and np.array_equal(B, B0)


def _case(name, level):
    """Return ``(cfg, plant, sdre config entry, bounds)`` of a paper config."""
    cfg = config.load(CONFIGS / f"{name}.toml")
    cc = next(c for c in cfg.controllers if c.name == "sdre")
    return cfg, cfg.make_plant(), cc, cfg.levels[level]


def _buffers(nu):
    return np.zeros(nu), np.zeros(nu), np.zeros(nu), np.zeros(4, np.int64)


CASES = [("flexjoint_caseA", 0), ("flexjoint_caseB", 0), ("flexjoint_caseB", -1),
         ("twolink_caseC", 0), ("twolink_caseD", -1), ("twolink_caseD_variant_textbook", 0)]


@pytest.mark.parametrize("name, level", CASES, ids=[f"{n}[{lv}]" for n, lv in CASES])
def test_kernel_gives_the_python_steps_inputs_along_a_run(name, level):
    cfg, plant, cc, bounds = _case(name, level)
    tr = simulate(plant, experiments.build_controller(cc), bounds, cfg.reference, cfg.dt,
                  T_RUN, cfg.max_step, cfg.fl_hold, cfg.clip_step, cfg.state_limit,
                  cfg.switch_step)
    assert tr.status == "ok"
    X = tr.x[:-1]
    r = np.asarray(cfg.reference, float).reshape(plant.n_y)
    pk = plant.kernel()
    oo = experiments.build_controller(cc)
    oo.reset(plant, cfg.dt, bounds)
    ref = [oo.step(k * cfg.dt, x, r) for k, x in enumerate(X)]
    scale = max(1.0, max(np.abs(res.u_raw).max() for res in ref))
    saturated = any(not np.array_equal(res.u, res.u_raw) for res in ref)
    assert saturated == bounds.active  # every bound here is met in the transient
    for compiled in (True, False):
        ck = experiments.build_controller(cc).kernel(plant, pk, cfg.dt, bounds, cfg.reference)
        step, fn = (ck.step.py_func, pk.sdc_error) if compiled else (ck.step.py_func,
                                                              pk.sdc_error.py_func)
        assert ck.plant_functions == ("sdc_error",) and not ck.holds_v and ck.check is None
        u_cmd, u_raw, v, stats = _buffers(plant.n_u)
        for k, (x, res) in enumerate(zip(X if compiled else X[:N_PY], ref)):
            assert step(fn, k * cfg.dt, x, r, pk.params, ck.data, u_cmd, u_raw, v, stats) == 0
            np.testing.assert_allclose(u_raw, res.u_raw, rtol=1e-10, atol=1e-12 * scale)
            np.testing.assert_allclose(u_cmd, res.u, rtol=1e-10, atol=1e-12 * scale)
            assert np.isnan(v).all()
            assert list(stats) == [0, 1, 0, int(res.fallback)] and not res.fallback


def test_first_sample_elsewhere_and_the_fallback_call_scipy_as_the_python_step_does():
    cfg, plant, cc, bounds = _case("flexjoint_caseB", 0)
    pk = plant.kernel()
    r = np.asarray(cfg.reference, float)
    X = [np.array([0.3, 0.5, 0.2, -0.4]), np.array([0.31, 0.45, 0.21, -0.3])]
    oo = experiments.build_controller(cc)
    oo.reset(plant, cfg.dt, bounds)
    ck = experiments.build_controller(cc).kernel(plant, pk, cfg.dt, bounds, cfg.reference)
    u_cmd, u_raw, v, stats = _buffers(1)
    P = ck.data[8]  # the previous sample's Riccati solution
    for k, x in enumerate(X):
        if k == 1:  # a start that does not stabilize: Newton-Kleinman fails, CARE answers
            oo.P = -np.eye(4)
            P[:, :] = -np.eye(4)
        res = oo.step(k * cfg.dt, x, r)
        assert ck.step.py_func(pk.sdc_error, k * cfg.dt, x, r, pk.params, ck.data, u_cmd, u_raw, v,
                       stats) == 0
        assert stats[3] == int(res.fallback) == k
        np.testing.assert_allclose(u_cmd, res.u, rtol=1e-12)
        np.testing.assert_allclose(P, oo.P, rtol=1e-12)


def test_a_reference_other_than_the_set_up_one_fails_with_a_reason():
    plant = FlexJoint()
    ctl = Sdre()
    ck = ctl.kernel(plant, plant.kernel(), 0.01, InputBounds.none(1), (0.6,))
    code = ck.step.py_func(plant.kernel().sdc_error, 0.0, np.zeros(4), np.array([0.5]),
                   plant.kernel().params, ck.data, *_buffers(1))
    assert code == 1 and "reference" in ck.failures[code - 1]


def test_settings_without_a_compiled_form_say_why():
    plant = FlexJoint()
    bounds = InputBounds.none(1)
    with pytest.raises(NoCompiledForm, match="riccati"):
        Sdre(SdreParams(riccati="care")).kernel(plant, plant.kernel(), 0.01, bounds, (0.6,))
    bare = replace(plant.kernel(), sdc_error=None)
    with pytest.raises(NoCompiledForm, match="sdc_error"):
        Sdre().kernel(plant, bare, 0.01, bounds, (0.6,))
