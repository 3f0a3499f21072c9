"""LQT-FL, SDRE and MPC-TSF against independent truths."""

import math

import control
import numpy as np
import pytest
import scipy.linalg as sla

from bench.controllers import InputBounds, LqtFl, LqtFlParams, MpcTsf, MpcTsfParams, Sdre
from bench.controllers.feedback_linearization import brunovsky
from bench.controllers.laguerre import LaguerreNetwork, augmented_model, prediction_matrices
from bench.controllers.sdre import newton_kleinman
from bench.plants import FlexJoint, FlexJointParams
from bench.simulate import simulate


def jacobian(f, x, h=1e-7):
    x = np.asarray(x, float)
    cols = [(np.array(f(x + h * e)) - np.array(f(x - h * e))) / (2 * h) for e in np.eye(len(x))]
    return np.array(cols).T


# --- LQT-FL --------------------------------------------------------------------------------
@pytest.mark.parametrize("form", ["error", "integral", "augmented"])
def test_lqt_gain_equals_control_lqr(form):
    plant = FlexJoint()
    c = LqtFl(LqtFlParams(form=form))
    c.reset(plant, 0.01, InputBounds.none(1))
    A, B, C = brunovsky((4,))
    if form == "integral":
        A = np.block([[A, np.zeros((4, 1))], [C, np.zeros((1, 1))]])
        B = np.vstack([B, [[0.0]]])
    elif form == "augmented":
        A, B = augmented_model(A, B, C)
    K, _, _ = control.lqr(A, B, np.eye(A.shape[0]), np.eye(1))
    np.testing.assert_allclose(c.K, K, rtol=1e-9)


def test_lqt_output_is_saturated_and_holds_the_reference_unconstrained():
    p = FlexJoint()
    tr = simulate(p, LqtFl(LqtFlParams(form="error")), InputBounds.none(1), [0.6], 0.01, 40.0,
                  0.0025, "v")
    assert abs(tr.y[-1, 0] - 0.6) < 1e-6
    tr = simulate(p, LqtFl(), InputBounds((-1.0,), (1.0,)), [0.6], 0.01, 5.0, 0.0025, "u")
    assert np.abs(tr.u_cmd).max() <= 1.0 + 1e-12


# --- SDRE ----------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [FlexJointParams(), FlexJointParams(g=1.0, K=40.0, J=0.5)])
def test_sdc_factorization_reproduces_the_vector_field(params):
    p = FlexJoint(params)
    rng = np.random.default_rng(0)
    x_ref, u_ref = p.equilibrium([0.6])
    states = list(rng.uniform(-3, 3, size=(30, 4)))
    states.append(x_ref.copy())  # e1 = 0 exactly
    states.append(x_ref + np.array([1e-12, 0.3, -0.2, 0.1]))
    states.append(np.array([0.0, 0.1, 0.2, 0.3]))  # q1 = 0
    for x in states:
        u = rng.normal(size=1)
        A, B = p.sdc_error(x, x_ref, u_ref)
        lhs = np.array(p.dynamics(0, x, u))
        rhs = A @ (x - x_ref) + B @ (u - u_ref)
        np.testing.assert_allclose(rhs, lhs, rtol=1e-12, atol=1e-12)


def test_sdre_gain_at_the_equilibrium_is_the_lqr_gain_of_the_jacobian():
    p = FlexJoint()
    x_ref, u_ref = p.equilibrium([0.6])
    A, B = p.sdc_error(x_ref, x_ref, u_ref)
    J = jacobian(lambda x: p.dynamics(0, x, u_ref), x_ref)
    np.testing.assert_allclose(A, J, atol=1e-6)
    K_lqr, _, _ = control.lqr(J, B, np.eye(4), np.eye(1))
    # the whole gain, column by column, the second step through Newton-Kleinman
    c = Sdre()
    c.reset(p, 0.01, InputBounds.none(1))
    c.step(0.0, x_ref, np.array([0.6]))  # first sample: solve_continuous_are
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = 1e-9  # small enough that A(x) is the Jacobian to 1e-9
        res = c.step(0.0, x_ref + dx, np.array([0.6]))
        assert (u_ref[0] - res.u[0]) / 1e-9 == pytest.approx(K_lqr[0, j], rel=1e-5)
        assert not res.fallback


def test_sdre_counts_the_samples_where_newton_kleinman_failed(monkeypatch):
    # a Newton-Kleinman that fails at every third call: solve_continuous_are answers
    # there, the run goes on, and metrics.csv counts those samples in `fallbacks`
    import bench.controllers.sdre as sdre_mod
    from bench import config as cfg_mod
    from bench.experiments import plan
    from bench.experiments.runs import _rows
    from tests.conftest import CONFIGS

    real, calls = sdre_mod.newton_kleinman, [0]

    def flaky(*args, **kwargs):
        calls[0] += 1
        return (None, 1) if calls[0] % 3 == 0 else real(*args, **kwargs)

    monkeypatch.setattr(sdre_mod, "newton_kleinman", flaky)
    tr = simulate(FlexJoint(), Sdre(), InputBounds.none(1), [0.6], 0.01, 1.0, 0.0025, "u")
    assert tr.status == "ok" and calls[0] == 99  # every sample but the first
    assert tr.fallback.sum() == 33 and not tr.fallback[0]
    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseA.toml")
    spec = next(s for s in plan(cfg) if s.controller.name == "sdre")
    assert _rows(cfg, spec, FlexJoint(), tr, tr.status)[0]["fallbacks"] == 33


def test_newton_kleinman_matches_care_from_a_nearby_start():
    rng = np.random.default_rng(1)
    p = FlexJoint()
    x_ref, u_ref = p.equilibrium([0.6])
    Q, R = np.eye(4), np.eye(1)
    for _ in range(20):
        x1 = x_ref + rng.normal(scale=0.3, size=4)
        x2 = x1 + rng.normal(scale=0.01, size=4)
        A1, B = p.sdc_error(x1, x_ref, u_ref)
        A2, _ = p.sdc_error(x2, x_ref, u_ref)
        P1 = sla.solve_continuous_are(A1, B, Q, R)
        P2, it = newton_kleinman(A2, B, Q, R, P1)
        assert P2 is not None and it <= 3
        np.testing.assert_allclose(P2, sla.solve_continuous_are(A2, B, Q, R), rtol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_lyapunov_map_builds_the_kronecker_form(n):
    from bench.controllers.sdre import _lyapunov_map

    M = np.random.default_rng(n).normal(size=(n, n))
    eye = np.eye(n)
    i1, i2 = _lyapunov_map(n)
    a = np.append(M.ravel(), 0.0)
    L = a[i1] + a[i2]
    assert np.array_equal(L, np.kron(M, eye) + np.kron(eye, M))


def test_newton_kleinman_reports_a_destabilizing_start():
    A = np.array([[1.0, 0.0], [0.0, 2.0]])
    B = np.eye(2)
    P, _ = newton_kleinman(A, B, np.eye(2), np.eye(2), np.zeros((2, 2)))  # K = 0: unstable
    assert P is None


@pytest.mark.parametrize("hold", ["u", "v"])
def test_bound_share_is_zero_without_bounds_and_counts_a_bound_that_is_reached(hold):
    # with infinite bounds nothing can sit on one (an infinite bound once counted as
    # reached, at every sample, with the torque held)
    ctrl = Sdre() if hold == "u" else LqtFl()
    free = simulate(FlexJoint(), ctrl, InputBounds.none(1), [0.6], 0.01, 2.0, 0.0025, hold)
    assert free.bound_share.max() == 0.0 and free.clip_share.max() == 0.0
    tight = simulate(FlexJoint(), ctrl, InputBounds((-1.0,), (1.0,)), [0.6], 0.01, 2.0,
                     0.0025, hold)
    on = np.isclose(np.abs(tight.u_hi[:, 0]), 1.0) | np.isclose(np.abs(tight.u_lo[:, 0]), 1.0)
    assert on.any() and (tight.bound_share[:, 0] > 0).tolist() == on.tolist()


def test_sdre_holds_the_reference_through_the_steady_state_input():
    tr = simulate(FlexJoint(), Sdre(), InputBounds.none(1), [0.6], 0.01, 40.0, 0.0025, "u")
    assert abs(tr.y[-1, 0] - 0.6) < 1e-3
    assert tr.u[-1, 0] == pytest.approx(9.81 * math.sin(0.6), rel=1e-3)


# --- MPC-TSF -------------------------------------------------------------------------------
@pytest.mark.parametrize("premise_range", [math.pi, math.pi / 2, 1.0])
def test_blended_model_equals_the_vector_field_inside_the_sector(premise_range):
    p = FlexJoint()
    ts = p.ts_model(premise_range)
    rng = np.random.default_rng(2)
    for _ in range(50):
        x = rng.uniform(-1, 1, 4) * [premise_range, 3, premise_range, 3]
        u = rng.normal(size=1)
        A, B, C = ts.blend(x)
        np.testing.assert_allclose(A @ x + B @ u, p.dynamics(0, x, u), atol=1e-12)
        np.testing.assert_allclose(C @ x, p.output(x))
        assert ts.memberships(x).sum() == pytest.approx(1.0)
    # outside the sector the model is no longer exact
    x = np.array([premise_range + 0.5, 0, 0, 0]) if premise_range < math.pi else None
    if x is not None:
        A, B, _ = ts.blend(x)
        assert abs((A @ x)[1] - p.dynamics(0, x, [0.0])[1]) > 1e-3


def test_van_loan_and_square_root_agree_on_the_arms_fuzzy_models():
    from bench.plants import TwoLink

    ts = TwoLink().ts_model(2.0)
    nets = [LaguerreNetwork(0.9, 7)] * 2
    for x in ([0.0, 0.5, 0.0, 0.0], [0.3, 1.0, 0.4, -0.2]):
        A, B, C = ts.blend(x)
        A_g, B_g = augmented_model(A, B, C)
        a = prediction_matrices(A_g, B_g, 150 * np.eye(6), np.eye(2), nets, 15.0, "van-loan")
        b = prediction_matrices(A_g, B_g, 150 * np.eye(6), np.eye(2), nets, 15.0, "square-root")
        # Omega is far worse conditioned here (1e8 to 1e12): the two agree less closely
        np.testing.assert_allclose(a.K_mpc, b.K_mpc, rtol=1e-4, atol=1e-5 * np.abs(b.K_mpc).max())


def test_van_loan_and_square_root_agree_on_the_fuzzy_models():
    p = FlexJoint()
    ts = p.ts_model()
    net = LaguerreNetwork(0.5, 5)
    for q1 in (0.0, 0.6, 2.0, math.pi):
        A, B, C = ts.blend([q1, 0, 0, 0])
        A_g, B_g = augmented_model(A, B, C)
        a = prediction_matrices(A_g, B_g, np.eye(5), np.eye(1), [net], 100.0, "van-loan")
        b = prediction_matrices(A_g, B_g, np.eye(5), np.eye(1), [net], 100.0, "square-root")
        np.testing.assert_allclose(a.Omega, b.Omega, rtol=1e-9)
        np.testing.assert_allclose(a.K_eta, b.K_eta, rtol=1e-6, atol=1e-7 * np.abs(b.K_eta).max())


def test_mpc_tsf_keeps_u_within_bounds_and_tracks_when_it_can():
    p = FlexJoint(FlexJointParams(g=1.0))
    tr = simulate(p, MpcTsf(), InputBounds((-0.59,), (0.59,)), [0.6], 0.01, 40.0, 0.0025, "u")
    assert np.abs(tr.u_raw).max() <= 0.59 + 1e-9 and tr.qp_converged.all()
    # at a level it must reach, it meets it by its QP, before the shared saturation
    tr = simulate(p, MpcTsf(), InputBounds((-0.5,), (0.5,)), [0.6], 0.01, 10.0, 0.0025, "u")
    assert np.abs(tr.u_raw).max() <= 0.5 + 1e-9
    assert np.isclose(np.abs(tr.u_raw).max(), 0.5, atol=1e-9)
    tr = simulate(p, MpcTsf(), InputBounds((-0.59,), (0.59,)), [0.6], 0.01, 40.0, 0.0025, "u")
    assert abs(tr.y[-1, 0] - 0.6) < 0.012


def test_mpc_tsf_rebuilds_its_model_each_sample():
    c = MpcTsf(MpcTsfParams())
    p = FlexJoint()
    c.reset(p, 0.01, InputBounds.none(1))
    r = np.array([0.6])
    c.step(0, np.zeros(4), r)
    K0 = c.mpc.K_mpc.copy()
    c.step(0.01, np.array([2.0, 0, 2.0, 0]), r)
    assert not np.allclose(c.mpc.K_mpc, K0)
