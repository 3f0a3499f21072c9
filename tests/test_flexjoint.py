import math

import numpy as np
import pytest
import scipy.linalg as sla

from bench.controllers.feedback_linearization import brunovsky, v_bounds
from bench.integrate import rk4
from bench.plants import FeedbackLinearizable, FlexJoint, FlexJointParams, Plant


def random_states(rng, n=20):
    return rng.uniform([-2, -3, -2, -3], [2, 3, 2, 3], size=(n, 4))


def test_protocols():
    p = FlexJoint()
    assert isinstance(p, Plant) and isinstance(p, FeedbackLinearizable)
    assert sum(p.relative_degrees) == p.n_x


def test_equilibrium_is_at_rest():
    p = FlexJoint()
    x_e, u_e = p.equilibrium([0.6])
    np.testing.assert_allclose(p.dynamics(0, x_e, u_e), 0, atol=1e-12)
    assert u_e[0] == pytest.approx(9.81 * math.sin(0.6))  # 5.539 N m for Table 2


@pytest.mark.parametrize("params", [FlexJointParams(), FlexJointParams(I=0.5, J=2.0, K=30.0)])
def test_linearizing_law_gives_z4_dot_equal_v(params):
    # d/dt z(x) along the dynamics, by central differences, must be A z + B v under Eq. (6)
    p = FlexJoint(params)
    rng = np.random.default_rng(0)
    A, B, _ = brunovsky(p.relative_degrees)
    for x in random_states(rng):
        v = rng.normal()
        alpha, beta = p.linearizing_law(x)
        u = alpha + beta @ [v]
        assert u[0] == pytest.approx(p.fl_input(x, [v])[0], rel=1e-12)
        f = np.array(p.dynamics(0, x, u))
        h = 1e-6
        zdot = (np.array(p.fl_state(x + h * f)) - np.array(p.fl_state(x - h * f))) / (2 * h)
        expected = A @ np.array(p.fl_state(x)) + B[:, 0] * v
        np.testing.assert_allclose(zdot, expected, rtol=1e-6, atol=1e-5 * (1 + abs(v)))


def test_z_agrees_with_finite_differences_of_the_simulated_output():
    p = FlexJoint()
    dt = 1e-3
    x = [0.1, 0.0, 0.2, 0.0]
    X = [x]
    for k in range(4000):  # smooth open-loop torque
        t = k * dt
        x = rk4(lambda tt, xx: p.dynamics(tt, xx, (1.5 * math.sin(0.7 * tt),)), t, x, dt, 4)
        X.append(x)
    X = np.array(X)
    y = X[:, 0]
    Z = np.array([p.fl_state(xi) for xi in X])
    d1 = np.gradient(y, dt, edge_order=2)
    d2 = np.gradient(d1, dt, edge_order=2)
    d3 = np.gradient(d2, dt, edge_order=2)
    s = slice(10, -10)
    # central differences err by about dt^2/6 times the next derivative: 0.1 % of the range
    for d, k in ((d1, 1), (d2, 2), (d3, 3)):
        err = np.abs(d[s] - Z[s, k]).max() / np.abs(Z[:, k]).max()
        assert err < 1e-3, (k, err)
    # and a wrong z fails: z3 without the gravity term is off by far more
    z3_wrong = -100.0 * (X[:, 0] - X[:, 2])
    assert np.abs(d2[s] - z3_wrong[s]).max() / np.abs(Z[:, 2]).max() > 1e-2


def test_under_the_fl_law_z_follows_the_linear_chain():
    p = FlexJoint()
    A, B, _ = brunovsky(p.relative_degrees)
    dt = 0.01
    E = sla.expm(np.block([[A, B], [np.zeros((1, 5))]]) * dt)
    Ad, Bd = E[:4, :4], E[:4, 4:]
    rng = np.random.default_rng(1)
    vs = rng.normal(scale=0.5, size=2000)

    def drift(nsub):
        x = [0.0, 0.0, 0.0, 0.0]
        z = np.array(p.fl_state(x))
        worst = 0.0
        for k, vk in enumerate(vs):
            v = (float(vk),)
            x = rk4(lambda t, xx: p.dynamics(t, xx, p.fl_input(xx, v)), k * dt, x, dt, nsub)
            z = Ad @ z + Bd[:, 0] * v[0]
            worst = max(worst, np.abs(np.array(p.fl_state(x)) - z).max() / np.abs(z).max())
        return worst

    d4, d8 = drift(4), drift(8)
    assert d4 < 1e-7  # relative to the size of z
    assert d8 < d4 / 8  # and it is integration error: it falls with the step as h^4


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_v_bounds_map_to_the_u_bounds(sign):
    rng = np.random.default_rng(2)
    for _ in range(20):
        alpha = rng.normal(size=1)
        beta = np.array([[sign * rng.uniform(0.1, 3)]])
        lo, hi = sorted(rng.normal(size=2))
        v_min, v_max = v_bounds(alpha.tolist(), beta.tolist(), (lo,), (hi,))
        assert v_min[0] < v_max[0]
        u_at = sorted([alpha[0] + beta[0, 0] * v_min[0], alpha[0] + beta[0, 0] * v_max[0]])
        np.testing.assert_allclose(u_at, [lo, hi], rtol=1e-12, atol=1e-12)
        inside = rng.uniform(v_min[0], v_max[0])
        assert lo <= alpha[0] + beta[0, 0] * inside <= hi


def test_v_bounds_reject_coupled_or_singular_beta():
    with pytest.raises(ValueError, match="not diagonal"):
        v_bounds([0, 0], [[1, 0.5], [0, 1]], (-1, -1), (1, 1))
    with pytest.raises(ValueError, match="singular"):
        v_bounds([0], [[0.0]], (-1,), (1,))


def test_infinite_u_bounds_give_infinite_v_bounds():
    v_min, v_max = v_bounds([0.3], [[0.01]], (-math.inf,), (math.inf,))
    assert v_min == [-math.inf] and v_max == [math.inf]


def test_brunovsky_blocks():
    A, B, C = brunovsky((2, 3))
    assert A.shape == (5, 5) and B.shape == (5, 2) and C.shape == (2, 5)
    assert np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, k) @ B
                                            for k in range(5)])) == 5
    np.testing.assert_array_equal(C, [[1, 0, 0, 0, 0], [0, 0, 1, 0, 0]])


@pytest.mark.parametrize("bad", [dict(K=0.0), dict(I=-1.0), dict(g=-9.81)])
def test_bad_parameters_are_rejected(bad):
    with pytest.raises(ValueError):
        FlexJointParams(**bad)
