"""The two-link arm: physics, MIMO feedback linearization, coupled bounds, baselines."""

import numpy as np
import pytest

from bench.controllers import InputBounds, MpcFl, MpcFlParams
from bench.controllers.feedback_linearization import brunovsky
from bench.integrate import rk4
from bench.plants import TwoLink, TwoLinkParams
from bench.simulate import simulate

ARM = dict(p=0.9, N=7, Tp=15.0, Q=150.0, R=1.0)  # Eq. (49)


def coast(plant, x, seconds=5.0, h=1e-3):
    energies = [plant.kinetic_energy(x)]
    for k in range(int(seconds / h)):
        x = rk4(lambda t, xx: plant.dynamics(t, xx, (0.0, 0.0)), k * h, x, h, 1)
        energies.append(plant.kinetic_energy(x))
    return np.array(energies)


def test_textbook_coriolis_conserves_energy_and_the_printed_one_does_not():
    x0 = [0.0, 0.5, 1.0, -1.0]
    e_text = coast(TwoLink(TwoLinkParams(coriolis="textbook")), x0)
    e_print = coast(TwoLink(TwoLinkParams(coriolis="printed")), x0)
    assert np.abs(e_text - e_text[0]).max() / e_text[0] < 1e-9
    assert np.abs(e_print - e_print[0]).max() / e_print[0] > 0.1


def test_mass_matrix_is_symmetric_positive_definite():
    p = TwoLink()
    for th2 in np.linspace(-np.pi, np.pi, 37):
        M = p.mass_matrix([0.0, th2, 0, 0])
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("coriolis", ["printed", "textbook"])
def test_fl_law_makes_theta_ddot_equal_v(coriolis):
    p = TwoLink(TwoLinkParams(coriolis=coriolis))
    A, B, _ = brunovsky(p.relative_degrees)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(-2, 2, 4)
        v = rng.normal(size=2)
        u = p.fl_input(x, v)
        alpha, beta = p.linearizing_law(x)
        np.testing.assert_allclose(u, alpha + beta @ v, rtol=1e-12)
        f = np.array(p.dynamics(0, x, u))
        np.testing.assert_allclose(f[2:], v, rtol=1e-10, atol=1e-12)
        z = np.array(p.fl_state(x))
        zdot = np.array([f[0], f[2], f[1], f[3]])
        np.testing.assert_allclose(zdot, A @ z + B @ v, atol=1e-12)


@pytest.mark.parametrize("coriolis", ["printed", "textbook"])
def test_sdc_factorization_is_exact_and_the_jacobian_at_rest(coriolis):
    p = TwoLink(TwoLinkParams(coriolis=coriolis))
    x_ref, u_ref = p.equilibrium([0.5, 0.5])
    rng = np.random.default_rng(1)
    for _ in range(20):
        x, u = rng.uniform(-2, 2, 4), rng.normal(size=2)
        A, B = p.sdc_error(x, x_ref, u_ref)
        np.testing.assert_allclose(A @ (x - x_ref) + B @ (u - u_ref), p.dynamics(0, x, u),
                                   atol=1e-12)
    A, B = p.sdc_error(x_ref, x_ref, u_ref)
    h = 1e-7
    J = np.array([(np.array(p.dynamics(0, x_ref + h * e, u_ref)) -
                   np.array(p.dynamics(0, x_ref - h * e, u_ref))) / (2 * h)
                  for e in np.eye(4)]).T
    np.testing.assert_allclose(A, J, atol=1e-6)


def test_fuzzy_model_is_exact_at_the_corners_of_the_premise_box():
    p = TwoLink()
    ts = p.ts_model(2.0)
    rng = np.random.default_rng(2)
    for _ in range(20):
        th2 = float(rng.choice([0.0, np.pi]))  # cos(theta2) = +-1, sin(theta2) = 0
        x = np.array([rng.normal(), th2, rng.normal(), rng.normal()])
        u = rng.normal(size=2)
        A, B, C = ts.blend(x)
        np.testing.assert_allclose(A @ x + B @ u, p.dynamics(0, x, u), atol=1e-9)
        assert sum(ts.memberships(x)) == pytest.approx(1.0)
    # Inside the premise box the blend is -M~^-1 S(x) and M~^-1 exactly, with M~^-1 the
    # interpolation of M^-1 between cos(theta2) = -1 and 1: the Coriolis part is exact.
    def minv(c):
        m11, m12, m22 = p._a + 2 * p._b * c, p._d + p._b * c, p._d
        return np.linalg.inv(np.array([[m11, m12], [m12, m22]]))

    for _ in range(20):
        x = np.array([rng.normal(), rng.uniform(-3, 3), rng.uniform(-1, 1), rng.uniform(-1, 1)])
        A, B, _ = ts.blend(x)
        w = (np.cos(x[1]) + 1) / 2
        Mt = w * minv(1.0) + (1 - w) * minv(-1.0)
        np.testing.assert_allclose(B[2:], Mt, atol=1e-12)
        np.testing.assert_allclose(A[2:, 2:], -Mt @ np.array(p._coriolis_factor(x)), atol=1e-12)
        np.testing.assert_allclose(A[:2], np.hstack([np.zeros((2, 2)), np.eye(2)]))
    # elsewhere it approximates: M^-1 is not multilinear in cos(theta2)
    x = np.array([0.0, 1.2, 0.3, -0.2])
    A, B, _ = ts.blend(x)
    err = np.abs(A @ x + B @ [1.0, 1.0] - np.array(p.dynamics(0, x, [1.0, 1.0]))).max()
    assert err > 1e-6


@pytest.mark.parametrize("hold", ["u", "v"])
def test_coupled_bounds_hold_on_each_joint_at_every_sample(hold):
    p = TwoLink()
    # tighter than Case D, so that the coupled rows bind: Case D's never do for MPC-FL
    b = InputBounds((-0.3, -0.1), (0.3, 0.1))
    # Hildreth needs up to ~850 sweeps on these coupled rows; with the textbook cap of 38 it
    # stops early at a few samples (still within the bounds): bench solvers reports it
    ctrl = MpcFl(MpcFlParams(**ARM), qp_options={"max_iter": 2000})
    tr = simulate(p, ctrl, b, [0.5, 0.5], 0.01, 20.0, 0.0025, hold)
    assert tr.status == "ok" and tr.qp_converged.all()
    lo, hi = np.array(b.u_min), np.array(b.u_max)
    # MPC-FL applies no saturation of its own: this is its QP's doing
    assert (tr.u_cmd >= lo - 1e-9).all() and (tr.u_cmd <= hi + 1e-9).all()
    at_bound = np.isclose(np.abs(tr.u_cmd), hi, atol=1e-9)
    assert at_bound[:, 0].sum() > 5 and at_bound[:, 1].sum() > 5  # both joints' rows bind
    assert (tr.qp_iterations >= 2).sum() > 10
    assert np.abs(tr.y[-1] - 0.5).max() < 0.01


def test_coupled_rows_match_the_u_bounds_exactly():
    p = TwoLink()
    c = MpcFl(MpcFlParams(**ARM))
    b = InputBounds((-1.5, -0.3), (1.5, 0.3))
    c.reset(p, 0.01, b)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-1, 1, 4)
        c.v = rng.normal(size=2)
        alpha, beta = p.linearizing_law(x)
        G, h = c.coupled_rows(alpha, beta)
        eta = rng.normal(size=G.shape[1])
        u = alpha + beta @ (c.v + 0.01 * c.mpc._L0T @ eta)
        slack = h - G @ eta
        np.testing.assert_allclose(slack, [1.5 - u[0], u[0] + 1.5, 0.3 - u[1], u[1] + 0.3],
                                   atol=1e-12)
