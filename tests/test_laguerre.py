import mpmath as mp
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import quad_vec

from bench.controllers.feedback_linearization import brunovsky
from bench.controllers.laguerre import (
    LaguerreNetwork,
    augmented_model,
    phi_transpose,
    prediction_matrices,
)

JOINT = dict(p=0.5, N=5, Tp=100.0)  # Eq. (43)


def joint_model():
    A, B, C = brunovsky((4,))
    return augmented_model(A, B, C)  # five integrators from v' to e


@pytest.mark.parametrize("p,N", [(0.5, 5), (0.9, 7), (2.0, 3)])
def test_laguerre_functions_are_orthonormal(p, N):
    net = LaguerreNetwork(p, N)
    # integrate L(t) L(t)^T on [0, inf) numerically, independent of any closed form
    G, _ = quad_vec(lambda t: np.outer(net.L(t), net.L(t)), 0, np.inf, epsabs=1e-13,
                    epsrel=1e-13)
    np.testing.assert_allclose(G, np.eye(N), atol=1e-8)


def test_laguerre_matches_the_classical_formula():
    # l_1(t) = sqrt(2p) e^{-pt}, l_2(t) = sqrt(2p) (1 - 2pt) e^{-pt}
    p = 0.7
    net = LaguerreNetwork(p, 2)
    for t in (0.0, 0.3, 2.0):
        e = np.sqrt(2 * p) * np.exp(-p * t)
        np.testing.assert_allclose(net.L(t), [e, e * (1 - 2 * p * t)], rtol=1e-12)


def test_invalid_network_is_rejected():
    with pytest.raises(ValueError):
        LaguerreNetwork(0.0, 3)
    with pytest.raises(ValueError):
        LaguerreNetwork(1.0, 0)


def test_phi_matches_quadrature_of_eq32():
    A_g, B_g = joint_model()
    net = LaguerreNetwork(0.5, 5)
    tau = 3.7
    direct, _ = quad_vec(lambda g: sla.expm(A_g * (tau - g)) @ B_g @ net.L(g)[None, :],
                         0, tau, epsabs=1e-13, epsrel=1e-13)
    np.testing.assert_allclose(phi_transpose(A_g, B_g, [net], tau), direct, rtol=1e-9,
                               atol=1e-12)


def _quadrature_omega_psi(A_g, B_g, Q, R, net, Tp):
    """Eq. (34) by brute-force adaptive quadrature of Phi Q Phi^T and Phi Q expm(A_g tau)."""
    def integrand(t):
        PhiT = phi_transpose(A_g, B_g, [net], t)
        L = net.L(t)
        return np.hstack([PhiT.T @ Q @ PhiT + R * np.outer(L, L),
                          PhiT.T @ Q @ sla.expm(A_g * t)])
    val, _ = quad_vec(integrand, 0, Tp, epsabs=0, epsrel=1e-12, limit=2000)
    N = net.N
    return val[:, :N], val[:, N:]


@pytest.mark.parametrize("settings", [JOINT, dict(p=0.9, N=7, Tp=15.0)])
def test_omega_psi_match_fine_quadrature(settings):
    A_g, B_g = joint_model()
    net = LaguerreNetwork(settings["p"], settings["N"])
    Q, R = np.eye(5), 1.0
    pred = prediction_matrices(A_g, B_g, Q, np.eye(1) * R, [net], settings["Tp"])
    Om_q, Psi_q = _quadrature_omega_psi(A_g, B_g, Q, R, net, settings["Tp"])
    np.testing.assert_allclose(pred.Omega, Om_q, rtol=1e-6)
    np.testing.assert_allclose(pred.Psi, Psi_q, rtol=1e-6, atol=1e-6 * np.abs(Psi_q).max())
    # positive definite (symmetric by construction)
    assert np.linalg.eigvalsh(pred.Omega).min() > 0


def _mp_gain(A_g, B_g, Q, R, net, Tp, dps=60):
    """K_eta = Omega^-1 Psi in 60-digit arithmetic by Van Loan's block exponential."""
    mp.mp.dps = dps
    N, n_chi = net.N, A_g.shape[0]
    n = N + n_chi
    F = np.zeros((n, n))
    F[:N, :N] = net.A_l.T
    F[N:, :N] = B_g @ net.L0[None, :]
    F[N:, N:] = A_g
    Qbar = sla.block_diag(R * np.outer(net.L0, net.L0), Q)
    M = mp.matrix(2 * n, 2 * n)
    for i in range(n):
        for j in range(n):
            M[i, j] = -mp.mpf(F[j, i]) * Tp
            M[i, n + j] = mp.mpf(Qbar[i, j]) * Tp
            M[n + i, n + j] = mp.mpf(F[i, j]) * Tp
    E = mp.expm(M)
    G = E[n:, n:].T * E[:n, n:]
    Om, Psi = G[:N, :N], G[:N, N:]
    K = mp.inverse(Om) * Psi
    return np.array(K.tolist(), dtype=float), np.array(Om.tolist(), dtype=float)


def test_gain_agrees_with_60_digit_computation_where_a_plain_solve_does_not():
    A_g, B_g = joint_model()
    net = LaguerreNetwork(**{k: JOINT[k] for k in ("p", "N")})
    pred = prediction_matrices(A_g, B_g, np.eye(5), np.eye(1), [net], JOINT["Tp"])
    K_ref, Om_ref = _mp_gain(A_g, B_g, np.eye(5), 1.0, net, JOINT["Tp"])
    assert np.linalg.cond(Om_ref) > 1e10  # the paper's setting is this badly conditioned
    rel = np.abs(pred.K_eta - K_ref).max() / np.abs(K_ref).max()
    assert rel < 1e-10
    # a Cholesky solve on Omega, even on the exactly rounded Omega, is far less accurate
    K_chol = sla.cho_solve(sla.cho_factor(Om_ref), pred.Psi)
    rel_chol = np.abs(K_chol - K_ref).max() / np.abs(K_ref).max()
    assert rel < rel_chol / 100
    np.testing.assert_allclose(pred.K_mpc[0], net.L0 @ K_ref, rtol=1e-10)


@pytest.mark.parametrize("Tp,expect_identity", [(100.0, True), (2.0, False)])
def test_r_l_is_the_exact_integral(Tp, expect_identity):
    # with Q = 0, Omega is R_L = R int_0^Tp L L^T alone: R I once the functions have decayed
    A_g, B_g = joint_model()
    net = LaguerreNetwork(0.5, 5)
    R = 2.5
    pred = prediction_matrices(A_g, B_g, np.zeros((5, 5)), np.eye(1) * R, [net], Tp)
    exact, _ = quad_vec(lambda t: R * np.outer(net.L(t), net.L(t)), 0, Tp, epsabs=1e-14)
    np.testing.assert_allclose(pred.Omega, exact, atol=1e-10)
    assert np.allclose(pred.Omega, R * np.eye(5), atol=1e-10) == expect_identity
