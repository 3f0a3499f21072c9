"""MPC-JL: the Laguerre MPC on the Jacobian linearization (beyond the paper)."""

import numpy as np
import pytest

from bench.controllers import InputBounds, MpcFl, MpcFlParams, MpcJl, MpcJlParams
from bench.plants import FlexJoint, TwoLink
from bench.plants.base import jacobians
from bench.simulate import simulate


def test_jacobians_of_the_joint_are_the_analytic_ones():
    p = FlexJoint()
    x_e, u_e = p.equilibrium([0.6])
    A, B, C = jacobians(p, x_e, u_e)
    q = p.params
    a21 = -(q.M * q.g * q.L * np.cos(x_e[0]) + q.K) / q.I
    A_ref = np.array([[0, 1, 0, 0], [a21, 0, q.K / q.I, 0], [0, 0, 0, 1],
                      [q.K / q.J, 0, -q.K / q.J, 0]])
    np.testing.assert_allclose(A, A_ref, atol=1e-7)
    np.testing.assert_allclose(B, [[0], [0], [0], [1 / q.J]], atol=1e-9)
    np.testing.assert_allclose(C, [[1, 0, 0, 0]], atol=1e-9)


def test_jacobians_of_the_arm_at_rest_are_its_sdc_matrices():
    # at rest the arm's exact SDC factorization is its Jacobian (bench/plants/twolink.py)
    p = TwoLink()
    x_e, u_e = p.equilibrium([0.5, 0.5])
    A, B, _ = jacobians(p, x_e, u_e)
    A_sdc, B_sdc = p.sdc_error(x_e, x_e, u_e)
    np.testing.assert_allclose(A, A_sdc, atol=1e-9)
    np.testing.assert_allclose(B, B_sdc, atol=1e-9)


class DoubleIntegrator:
    """``y'' = u``: its Jacobian is the Brunovsky chain, and its linearizing law ``u = v``."""

    name = "double_integrator"
    n_x, n_u, n_y = 2, 1, 1
    state_names, input_names, output_names = ("y", "y_dot"), ("u",), ("y",)
    relative_degrees = (2,)

    def initial_state(self):
        return (0.0, 0.0)

    def dynamics(self, t, x, u):
        return (x[1], u[0])

    def output(self, x):
        return (x[0],)

    def equilibrium(self, y_ref):
        return np.array([y_ref[0], 0.0]), np.zeros(1)

    def fl_state(self, x):
        return (x[0], x[1])

    def linearizing_law(self, x):
        return np.zeros(1), np.eye(1)

    def fl_input(self, x, v):
        return (v[0],)


@pytest.mark.parametrize("bounds", [InputBounds.none(1), InputBounds((-0.2,), (0.2,))])
def test_mpc_jl_is_mpc_fl_where_the_jacobian_is_the_chain(bounds):
    prm = dict(p=0.8, N=4, Tp=8.0, Q=10.0, R=1.0)
    jl = simulate(DoubleIntegrator(), c_jl := MpcJl(MpcJlParams(**prm)), bounds, [1.0], 0.01,
                  10.0, 0.01, "v")
    fl = simulate(DoubleIntegrator(), c_fl := MpcFl(MpcFlParams(**prm)), bounds, [1.0], 0.01,
                  10.0, 0.01, "v")
    # the same matrices (the square-root method, on (A, B, C) equal up to the central
    # differences' rounding, about 1e-10)...
    np.testing.assert_allclose(c_jl.mpc.pred.Omega, c_fl.mpc.pred.Omega, rtol=1e-9)
    np.testing.assert_allclose(c_jl.mpc.pred.Psi, c_fl.mpc.pred.Psi, rtol=1e-9, atol=1e-12)
    # ... and so the same closed loop
    np.testing.assert_allclose(jl.u, fl.u, atol=1e-7)
    assert np.abs(jl.y[-1] - 1.0).max() < 1e-2
    if bounds.active:
        assert np.abs(jl.u).max() <= 0.2 + 1e-12 and np.isclose(np.abs(jl.u).max(), 0.2)


def test_mpc_jl_keeps_the_arms_torques_within_their_bounds_and_tracks():
    b = InputBounds((-1.5, -0.3), (1.5, 0.3))
    tr = simulate(TwoLink(), MpcJl(MpcJlParams(p=0.9, N=7, Tp=15.0, Q=150.0, R=1.0)), b,
                  [0.5, 0.5], 0.01, 20.0, 0.01, "v")
    assert tr.status == "ok"
    assert np.all(tr.u_raw <= np.array(b.u_max) + 1e-9)
    assert np.all(tr.u_raw >= np.array(b.u_min) - 1e-9)
    np.testing.assert_allclose(tr.y[-1], [0.5, 0.5], atol=1e-3)


def test_mpc_jl_holds_the_joint_where_its_equilibrium_input_is_not_zero():
    # x_e and u_e = M g L sin(0.6) = 5.54 N m are far from zero here: the model must be
    # taken about them (chi = [A (x - x_e) + B (u - u_e); y - r])
    p = FlexJoint()
    x_e, u_e = p.equilibrium([0.6])
    tr = simulate(p, MpcJl(), InputBounds.none(1), [0.6], 0.01, 60.0, 0.0025, "v")
    assert abs(tr.y[-1, 0] - 0.6) < 2e-3
    assert abs(tr.u[-1, 0] - u_e[0]) < 2e-2
