"""MPC-FL with an extended-state observer (issue 18): the observer against an analytic
disturbance, its poles as placed, nominal runs that are plain MPC-FL's, the engines'
agreement under mismatch, the recovery itself, and bad settings in one line."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bench import engine
from bench import simulate as sim
from bench.controllers.base import InputBounds
from bench.controllers.mpc_fl import MpcFl, MpcFlParams
from bench.controllers.observer import ChainObserver
from bench.plants import FlexJoint, TwoLink
from tests.conftest import assert_one_line, case_b_with

QP = {"max_iter": 38, "tol": 1e-10}


@pytest.mark.parametrize("r, m", [(4, 3), (2, 3), (4, 4), (2, 1)])
def test_the_observer_finds_a_polynomial_disturbance_and_the_chains_derivatives(r, m):
    """``y^(r) = v + sigma(t)``, sigma a polynomial of degree m - 1, v held random over each
    interval: integrated by scipy's solve_ivp (not by the observer's discretization), the
    observer's sigma and derivatives of y converge to the analytic ones."""
    dt, omega = 0.01, 40.0
    coef = [0.7, -1.3, 2.1, -0.4][:m]  # sigma(t) = sum c_k t^k

    def sigma(t, d=0):
        return sum(c * math.perm(k, d) * t ** (k - d) for k, c in enumerate(coef) if k >= d)

    rng = np.random.default_rng(7)
    ob = ChainObserver(r, m, omega, dt)
    s, ob_v = np.zeros(r), 0.0
    for k in range(300):
        v = float(rng.uniform(-1, 1))
        ob.update(s[0], ob_v)  # the v applied over the interval before (none at first)
        ob_v = v
        sol = solve_ivp(lambda t, q: np.r_[q[1:], v + sigma(t)], (k * dt, (k + 1) * dt), s,
                        rtol=1e-12, atol=1e-13)
        s = sol.y[:, -1]
    est = ob.update(s[0], ob_v)  # at t = 300 dt, after the last interval
    t = 300 * dt
    np.testing.assert_allclose(est[:r], s, rtol=1e-7, atol=1e-8)
    for d in range(m):
        assert abs(est[r + d] - sigma(t, d)) < 1e-4 * (1 + abs(sigma(t, d)))  # y^(r + d)


@pytest.mark.parametrize("r, m, omega", [(4, 3, 40.0), (4, 1, 150.0), (2, 3, 5.0),
                                         (2, 6, 80.0), (4, 4, 20.0)])
def test_the_error_poles_are_where_they_are_asked(r, m, omega):
    ob = ChainObserver(r, m, omega, 0.01)
    got = np.sort(ob.error_poles().real)
    want = np.sort(np.exp(-omega * 0.01 * (1 + 0.05 * np.arange(r + m))))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.abs(ob.error_poles().imag).max() < 1e-6


def _objects(monkeypatch):
    """Make engine.run take the loop over the objects' methods (MpcFl.step)."""
    from bench.kernels.base import NoCompiledForm

    def none(*args, **kwargs):
        raise NoCompiledForm("the objects' path, for the test")
    monkeypatch.setattr(engine, "compiled_form", none)


@pytest.mark.parametrize("plant, bound, ref, t_final", [
    (FlexJoint(), None, [0.6], 8.0),
    (FlexJoint(), 1.9, [0.6], 8.0),
    (TwoLink(), None, [0.5, 0.5], 4.0),
    (TwoLink(), 6.1, [0.5, 0.5], 4.0),
])
def test_on_the_exact_model_it_is_plain_mpc_fl(plant, bound, ref, t_final, monkeypatch):
    """The prediction of the observer is then exact, its innovation zero: the runs are
    plain MPC-FL's to rounding, on both engines (the compiled one and the objects'), up to
    the first interval in which the FL law's input is clipped (the joint at +-1.9 from
    6.5 s). There the truth does not follow ``y^(r) = v`` and the observer takes the
    clipping for a disturbance (README "An observer for model mismatch")."""
    b = InputBounds((-bound,) * plant.n_u, (bound,) * plant.n_u) if bound else \
        InputBounds((-math.inf,) * plant.n_u, (math.inf,) * plant.n_u)
    prm = {"p": 0.9, "N": 7, "Tp": 15.0, "Q": 150.0} if plant.n_u == 2 else {}

    def run(obs, **kw):
        return engine.run(plant, MpcFl(MpcFlParams(**prm, observer=obs), qp_options=QP), b,
                          ref, 0.01, t_final, 0.0025, "v", **kw)
    plain, eso = run("none"), run("eso")
    assert eso.engine == "compiled" and eso.status == "ok"
    clipped = np.flatnonzero((plain.clip_share > 0).any(axis=1))
    n = clipped[0] if len(clipped) else len(plain.u)
    assert (n < len(plain.u)) == (bound == 1.9)  # the joint's +-1.9 clips in 8 s, no other
    np.testing.assert_allclose(eso.y[:n + 1], plain.y[:n + 1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(eso.u[:n], plain.u[:n], rtol=0, atol=1e-7)
    if bound:
        assert np.abs(eso.u).max() <= bound + 1e-9 and (eso.bound_share > 0).any() == (
            bound == 1.9)
    _objects(monkeypatch)
    objects = run("eso")
    assert objects.engine == "python-objects"
    np.testing.assert_allclose(objects.y, eso.y, rtol=0, atol=1e-8)


def _mismatch(M: float = 1.2):
    truth = FlexJoint(FlexJoint.Params(M=M))
    return truth, FlexJoint()


def test_under_mismatch_the_engines_agree(monkeypatch):
    truth, model = _mismatch()
    b = InputBounds((-4.5,), (4.5,))

    def run():
        return engine.run(truth, MpcFl(MpcFlParams(observer="eso"), qp_options=QP), b, [0.6],
                          0.01, 10.0, 0.0025, "v", model=model)
    compiled = run()
    _objects(monkeypatch)
    objects = run()
    assert (compiled.engine, objects.engine) == ("compiled", "python-objects")
    np.testing.assert_allclose(objects.y, compiled.y, rtol=0, atol=1e-8)
    np.testing.assert_allclose(objects.u, compiled.u, rtol=0, atol=1e-6)
    assert np.abs(compiled.u).max() <= 4.5 + 1e-9  # the bounds hold with the cancellation


def test_it_recovers_the_nominal_response_where_plain_mpc_fl_diverges():
    """The link 20 % heavier than the model, Case A's reference, 40 s: plain MPC-FL swings
    away by hundreds of radians; with the observer the run settles in the 2 % band, its
    RMSE within 2 % of the nominal run's."""
    truth, model = _mismatch()
    none = InputBounds((-math.inf,), (math.inf,))

    def run(obs, plant):
        return engine.run(plant, MpcFl(MpcFlParams(observer=obs), qp_options=QP), none, [0.6],
                          0.01, 40.0, 0.0025, "v", model=model)
    plain, eso, nominal = run("none", truth), run("eso", truth), run("none", model)

    def rmse(tr):
        return float(np.sqrt(np.mean((tr.y[:, 0] - 0.6) ** 2)))
    assert np.abs(plain.y[:, 0]).max() > 10.0
    assert abs(rmse(eso) / rmse(nominal) - 1) < 0.02
    late = eso.t >= 25.0
    assert np.abs(eso.y[late, 0] - 0.6).max() < 0.02 * 0.6


@pytest.mark.parametrize("line, word", [
    ('observer = "kalman"', "controller[0].observer: expected 'none' or 'eso'"),
    ("observer_bandwidth = -5.0", "controller[0].observer_bandwidth: expected a positive"),
    ("observer_order = 0", "controller[0].observer_order: expected a disturbance order"),
    ('observer = "eso"\nobserver_bandwidth = 1000.0',
     "controller[0].observer_bandwidth: expected a bandwidth whose observer"),
    ('observer = "eso"\nconstraint_points = 3', "controller[0].observer: expected 'none' with"),
])
def test_a_bad_observer_is_one_line(tmp_path, line, word):
    assert_one_line(case_b_with(tmp_path, line), tmp_path, word)


def test_the_objects_path_is_what_the_loop_runs_without_a_compiled_form():
    """sim.simulate (the loop over the objects) with the observer: u within the bounds."""
    truth, model = _mismatch(0.8)
    b = InputBounds((-1.9,), (1.9,))
    tr = sim.simulate(truth, MpcFl(MpcFlParams(observer="eso"), qp_options=QP), b, [0.6], 0.01,
                      3.0, 0.0025, "v", model=model)
    assert tr.status == "ok" and np.abs(tr.u).max() <= 1.9 + 1e-9


@pytest.mark.parametrize("form", ["error", "integral", "augmented"])
def test_lqt_fl_takes_the_observer_too(form, monkeypatch):
    """LQT-FL's three forms with the observer: on the exact model its runs are plain
    LQT-FL's; with the link 20 % heavier, where plain LQT-FL ends far off (or swings away),
    the run ends on the reference, its RMSE within 2 % of the nominal run's; the engines
    agree."""
    from bench.controllers.lqt_fl import LqtFl, LqtFlParams

    truth, model = _mismatch()
    none = InputBounds((-math.inf,), (math.inf,))

    def run(obs, plant, t_final=30.0):
        return engine.run(plant, LqtFl(LqtFlParams(form=form, observer=obs)), none, [0.6],
                          0.01, t_final, 0.0025, "v", model=model)
    nominal, exact = run("none", model), run("eso", model)
    np.testing.assert_allclose(exact.y, nominal.y, rtol=0, atol=1e-9)
    plain, eso = run("none", truth), run("eso", truth)

    def rmse(tr):
        return float(np.sqrt(np.mean((tr.y[:, 0] - 0.6) ** 2)))
    assert abs(plain.y[-1, 0] - 0.6) > 0.1  # far outside the 2 % band (0.012)
    assert abs(eso.y[-1, 0] - 0.6) < 0.02 * 0.6 and abs(rmse(eso) / rmse(nominal) - 1) < 0.02
    _objects(monkeypatch)
    objects = run("eso", truth, 5.0)
    assert objects.engine == "python-objects"
    np.testing.assert_allclose(objects.y, eso.y[:len(objects.y)], rtol=0, atol=1e-8)


@pytest.mark.parametrize("plant, bound, ref, Q", [(FlexJoint(), 7.0, [0.6], 1.0),
                                                  (TwoLink(), 6.0, [0.5, 0.5], 150.0)])
def test_lqt_fl_with_the_observer_does_not_wind_up_on_its_saturation(plant, bound, ref, Q,
                                                                    monkeypatch):
    """LQT-FL saturates its input at the sample. Fed the v it asked for, the observer took
    the saturation for a disturbance and wound up (the joint at +-7 on the exact model
    ended at -7,133 rad); fed the v the saturated input realises, its runs are plain
    LQT-FL's within 1 % of RMSE, on both engines."""
    from bench.controllers.lqt_fl import LqtFl, LqtFlParams

    b = InputBounds((-bound,) * plant.n_u, (bound,) * plant.n_u)

    def run(obs, t_final=30.0):
        return engine.run(plant, LqtFl(LqtFlParams(Q=Q, form="integral", observer=obs)), b,
                          ref, 0.01, t_final, 0.0025, "v")
    plain, eso = run("none"), run("eso")
    assert (plain.clip_share > 0).any() and eso.status == "ok"

    def rmse(tr):
        return np.sqrt(np.mean((tr.y - np.array(ref)) ** 2, axis=0))
    np.testing.assert_allclose(rmse(eso), rmse(plain), rtol=0.01)
    assert np.abs(eso.y[-1] - ref).max() < 0.02 * 0.5
    _objects(monkeypatch)
    objects = run("eso", 5.0)
    np.testing.assert_allclose(objects.y, eso.y[:len(objects.y)], rtol=0, atol=1e-8)


def test_it_starts_at_the_measured_chain_so_a_plant_at_rest_off_zero_stays_put():
    """The joint at rest at its set point from t = 0: started at zero, the observer's first
    samples swung the input to +-60 kN m and the run ended off the reference; started at
    the chain the first measurement gives, the run is plain MPC-FL's."""
    x_s, _ = FlexJoint().equilibrium([0.6])
    plant = FlexJoint(x0=list(x_s))
    none = InputBounds((-math.inf,), (math.inf,))
    runs = [engine.run(plant, MpcFl(MpcFlParams(observer=o), qp_options=QP), none, [0.6],
                       0.01, 5.0, 0.0025, "v") for o in ("none", "eso")]
    np.testing.assert_allclose(runs[1].y, runs[0].y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=0, atol=1e-6)
    assert abs(runs[1].y[-1, 0] - 0.6) < 1e-6


def test_mpc_jl_refuses_the_observer():
    from bench.controllers.mpc_jl import MpcJlParams

    with pytest.raises(ValueError) as e:
        MpcJlParams(observer="eso")
    assert e.value.args[0] == "observer" and "mpc_jl" in e.value.args[1]
    MpcJlParams(observer="none")
