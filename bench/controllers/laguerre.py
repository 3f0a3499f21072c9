r"""Laguerre networks and the prediction matrices of continuous-time MPC.

The control-rate trajectory over the prediction horizon is expanded in
orthonormal Laguerre functions (Eqs. 18-19, 27): ``v_i'(tau) = L_i(tau)^T eta_i``
with ``L_i(tau) = expm(A_l tau) L_i(0)``, the *Laguerre network* of input ``i``
with scaling factor ``p_i`` (the decay rate) and ``N_i`` functions.

For the augmented model ``chi' = A_g chi + B_g v'`` (Eq. 24) the cost (Eq. 26)
over the horizon ``Tp`` is a quadratic form in ``(eta, chi)``::

    J = eta^T Omega eta + 2 eta^T Psi chi + chi^T G_chichi chi

with ``Omega`` and ``Psi`` of Eq. (34); ``R_L`` in ``Omega`` is taken as the exact
``int_0^Tp L R L^T``, equal to the paper's ``R`` times the identity once the
functions have decayed (to 1e-12 for both of the paper's settings).

How they are computed
---------------------
Write ``xi(tau) = expm(A_l^T tau) eta`` so that ``v' = L(0)^T xi``; then
``s = [xi; chi]`` obeys the linear ODE ``s' = F s`` and
``J = s(0)^T G s(0)`` with the Gramian ``G = int_0^Tp expm(F^T t) Qbar expm(F t) dt``.
The chains of integrators in ``A_g`` make ``G`` span many decades (with the
paper's joint settings ``Omega`` has a condition number near 2.5e11), and Van
Loan's one-shot block exponential loses all accuracy at ``Tp = 100`` (it needs
``expm(+p Tp)``). Here ``G`` is built in *square-root form*: a 12-point
Gauss-Legendre rule, accurate to rounding on so short an interval, gives a
factor of the Gramian over a short interval ``h``, and
``G(2T) = G(T) + expm(F^T T) G(T) expm(F T)`` doubles it, each time re-
triangularised by a QR factorization. The result is an upper-triangular ``S``
with ``G = S^T S``; its leading block ``R11`` is a Cholesky-like factor of
``Omega``, and ``Omega^{-1} Psi = R11^{-1} R12`` is obtained by one triangular
solve, with an error near ``cond(R11) eps = sqrt(cond(Omega)) eps`` instead of
``cond(Omega) eps`` for a Cholesky solve on ``Omega`` itself.
``tests/test_laguerre.py`` checks the gain against a 60-digit computation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache, cached_property

import numpy as np
import scipy.linalg as sla
from scipy.linalg.lapack import dgeqrf as _geqrf
from scipy.linalg.lapack import dpotrf, dtrtrs

from bench.memo import memoized

_GAUSS_NODES = 12  # exact for polynomials of degree 23 on each short interval
_STEP_NORM = 0.5  # ||F|| h at most this on the starting interval


@dataclass(frozen=True)
class LaguerreNetwork:
    """``N`` continuous-time Laguerre functions with scaling factor ``p`` (Eq. 19).

    Parameters
    ----------
    p
        Scaling factor, the functions' decay rate [1/s]; positive.
    N
        Number of functions (and of coefficients ``eta``); at least one.
    """

    p: float
    N: int

    def __post_init__(self):
        if not self.p > 0:
            raise ValueError(f"Laguerre scaling factor p must be positive, got {self.p}")
        if self.N < 1:
            raise ValueError(f"number of Laguerre functions N must be >= 1, got {self.N}")

    @cached_property
    def A_l(self) -> np.ndarray:
        """``A_l`` of Eq. (19): ``-p`` on the diagonal, ``-2p`` below it."""
        n = self.N
        return -self.p * np.eye(n) - 2.0 * self.p * np.tril(np.ones((n, n)), -1)

    @cached_property
    def L0(self) -> np.ndarray:
        """``L(0) = sqrt(2p) [1 ... 1]^T`` of Eq. (19)."""
        return math.sqrt(2.0 * self.p) * np.ones(self.N)

    def L(self, t: float | np.ndarray) -> np.ndarray:
        """Return ``L(t) = expm(A_l t) L(0)`` (Eq. 18); shape ``(N,)`` or ``(len(t), N)``."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.array([sla.expm(self.A_l * ti) @ self.L0 for ti in ts])
        return out[0] if np.ndim(t) == 0 else out


def stack_networks(networks: Sequence[LaguerreNetwork]) -> tuple[np.ndarray, np.ndarray]:
    """Return the block-diagonal ``A_l`` and the ``(sum N_i, n_in)`` matrix of the ``L_i(0)``.

    With several inputs (Eq. 27) each input has its own network; ``eta`` stacks
    the ``eta_i`` and ``v' = L0_block^T xi``.
    """
    n_eta = sum(n.N for n in networks)
    A, L0 = np.zeros((n_eta, n_eta)), np.zeros((n_eta, len(networks)))
    start = 0
    for i, net in enumerate(networks):  # block diagonal (scipy's block_diag: 0.1 ms a call)
        A[start:start + net.N, start:start + net.N] = net.A_l
        L0[start:start + net.N, i] = net.L0
        start += net.N
    return A, L0


def augmented_model(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(A_g, B_g)`` of Eq. (25) for ``chi = [z'; e]``, ``chi' = A_g chi + B_g v'``."""
    n, m = B.shape
    A_g, B_g = np.zeros((n + C.shape[0],) * 2), np.zeros((n + C.shape[0], m))
    A_g[:n, :n], A_g[n:, :n], B_g[:n] = A, C, B
    return A_g, B_g


@dataclass(frozen=True)
class Prediction:
    """Prediction matrices of Eq. (34) and their accurate factorization.

    Attributes
    ----------
    Omega : (n_eta, n_eta) array
        Hessian of the cost in ``eta`` (Eq. 34), symmetric positive definite.
    Psi : (n_eta, n_chi) array
        Coupling of ``eta`` and ``chi`` (Eq. 34).
    R11 : (n_eta, n_eta) array
        Upper triangular, ``Omega = R11^T R11``.
    R12 : (n_eta, n_chi) array
        ``Psi = R11^T R12``.
    K_eta : (n_eta, n_chi) array
        ``Omega^{-1} Psi = R11^{-1} R12``: the unconstrained optimum is ``-K_eta chi``.
    L0 : (n_eta, n_in) array
        The stacked ``L_i(0)``; ``v'(0) = L0^T eta``.
    """

    Omega: np.ndarray
    Psi: np.ndarray
    R11: np.ndarray
    R12: np.ndarray
    K_eta: np.ndarray
    L0: np.ndarray

    @cached_property
    def K_mpc(self) -> np.ndarray:
        """Unconstrained state feedback ``v' = -K_mpc chi`` (Eqs. 40-41)."""
        return self.L0.T @ self.K_eta


def _psd_sqrt(M: np.ndarray) -> np.ndarray:
    """Return ``S`` with ``S^T S = M`` for a symmetric positive semidefinite ``M``."""
    w, V = np.linalg.eigh((M + M.T) / 2)
    if w.min() < -1e-12 * max(1.0, abs(w).max()):
        raise ValueError("weighting matrix is not positive semidefinite")
    return (V * np.sqrt(np.clip(w, 0.0, None))).T


def gramian_factor(F: np.ndarray, Qh: np.ndarray, T: float,
                   exponentials: Callable[[np.ndarray, float], np.ndarray] | None = None
                   ) -> np.ndarray:
    """Return upper-triangular ``S`` with ``S^T S = int_0^T expm(F^T t) Qh^T Qh expm(F t) dt``.

    Square-root doubling from a 12-point Gauss-Legendre rule on ``[0, T/2^m]``, see the
    module docstring. The exponentials at the nodes and at the doubling spans ``h 2^k``
    come from ``exponentials(F, T)`` (default :func:`node_exponentials`; they do not
    depend on the weight ``Qh``).
    """
    n = F.shape[0]
    E = (exponentials or node_exponentials)(F, T)
    _, _, w = _rule(T, len(E) - _GAUSS_NODES)  # m from E: F's norm is not taken twice
    rows = [math.sqrt(wi) * (Qh @ Ei) for Ei, wi in zip(E, w)]
    S = _triangularise(np.vstack(rows), n)
    for Ek in E[len(w):]:
        S = _triangularise(np.vstack([S, S @ Ek]), n)
    return S


def _rule(T: float, m: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Return the span ``h = T/2^m`` and the Gauss rule's nodes and weights on ``[0, h]``."""
    h = T / 2**m
    xg, wg = _gauss_rule()
    return h, (xg + 1.0) * h / 2.0, wg * h / 2.0


def node_exponentials(F: np.ndarray, T: float) -> np.ndarray:
    """Return ``expm(F t)`` at :func:`gramian_factor`'s nodes, then at its spans ``h 2^k``.

    One batched ``scipy.linalg.expm`` call: it runs the same algorithm on each slice (the
    same numbers to the bit as one call each), without the wrapper's cost paid 12 + m
    times (a sweep point's Gramian: 1.05 ms, then 0.69 ms).
    """
    norm = max(np.linalg.norm(F, 2), 1.0 / T)
    m = max(2, math.ceil(math.log2(T * norm / _STEP_NORM)))  # doublings: ||F|| h <= 1/2
    h, tau, _ = _rule(T, m)
    spans = h * 2.0 ** np.arange(m)  # h, 2h, 4h, ...: the same floats as doubling h
    return sla.expm(F[None] * np.concatenate([tau, spans])[:, None, None])


#: :func:`node_exponentials` kept by its arguments' bytes (:mod:`bench.memo`): the weights
#: of a sweep (``Q``, ``R``) change the Gramian but not these, 0.55 ms of its 0.7.
kept_node_exponentials = memoized(node_exponentials)


def _kept_gramian_factor(F: np.ndarray, Qh: np.ndarray, T: float) -> np.ndarray:
    """:func:`gramian_factor` from the kept exponentials (:data:`kept_node_exponentials`)."""
    return gramian_factor(F, Qh, T, kept_node_exponentials)


@cache
def _gauss_rule() -> tuple[np.ndarray, np.ndarray]:
    """Return the Gauss-Legendre nodes and weights on ``[-1, 1]`` (computing them: 0.7 ms)."""
    xg, wg = np.polynomial.legendre.leggauss(_GAUSS_NODES)
    xg.flags.writeable = wg.flags.writeable = False
    return xg, wg


#: :func:`gramian_factor` kept by its arguments' bytes (:mod:`bench.memo`), for the models
#: fixed over a run: a sweep's check and its run build the same controller.
kept_gramian_factor = memoized(_kept_gramian_factor)


def _triangularise(W: np.ndarray, n: int) -> np.ndarray:
    """Return the ``R`` of ``W = Q R`` (first ``n`` rows): ``scipy.linalg.qr(W, mode="r")``'s.

    LAPACK's ``geqrf`` is called as ``qr`` calls it (workspace from a query, then the
    factorization), without the wrapper's checks, which took 90 % of its time here.
    """
    if W.shape[0] < n:
        W = np.vstack([W, np.zeros((n - W.shape[0], n))])
    if not np.isfinite(W).all():
        raise ValueError("array must not contain infs or NaNs")
    W = np.asarray(W, dtype=float)
    qr, _, _, info = _geqrf(W, lwork=_geqrf_lwork(*W.shape))
    if info != 0:
        raise np.linalg.LinAlgError(f"geqrf failed (info = {info})")
    return np.triu(qr[:n])


@cache
def _geqrf_lwork(rows: int, cols: int) -> int:
    """Return the workspace ``geqrf`` asks for an array of this shape (its query's answer)."""
    return int(_geqrf(np.zeros((rows, cols)), lwork=-1)[2][0])


class PredictionBuilder:
    """Computes :class:`Prediction` for one set of weights, networks and horizon.

    Everything that does not depend on the model is prepared here once, so that a
    controller whose model changes at every sample (MPC-TSF) pays only for what does.

    Parameters
    ----------
    Q
        State weight, ``(n_chi, n_chi)``, positive semidefinite.
    R
        Input-rate weight, ``(n_in, n_in)``, positive definite.
    networks
        One Laguerre network per input.
    Tp
        Prediction horizon [s].
    method
        ``"square-root"`` (default): the square-root doubling of the module docstring,
        accurate however badly ``Omega`` is conditioned, about 2-10 ms.
        ``"van-loan"``: Van Loan's block exponential on ``[0, Tp/2^m]`` (``p h <= 1``)
        doubled without re-triangularisation, then a Cholesky solve: about 70 µs, and
        as accurate as the square-root form while ``Omega`` is well conditioned (for the
        joint's Takagi-Sugeno models ``cond(Omega)`` is near 30 and the two agree to
        1e-7 or better; for the Brunovsky chain it is 2.5e11 and only the square-root form will do).
    """

    def __init__(self, Q: np.ndarray, R: np.ndarray, networks: Sequence[LaguerreNetwork],
                 Tp: float, method: str = "square-root"):
        if method not in ("square-root", "van-loan"):
            raise ValueError(f"unknown Gramian method {method!r}")
        self.method, self.Tp = method, float(Tp)
        self.Al, self.L0 = stack_networks(networks)
        self.n_eta, self.n_in = self.L0.shape
        Q, R = np.asarray(Q, float), np.asarray(R, float)
        self.n_chi = Q.shape[0]
        n = self.n_eta + self.n_chi
        self.n = n
        self._Qh = np.zeros((self.n_chi + self.n_in, n))
        self._Qh[:self.n_chi, self.n_eta:] = _psd_sqrt(Q)
        self._Qh[self.n_chi:, :self.n_eta] = np.linalg.cholesky(R).T @ self.L0.T
        self._Qbar = self._Qh.T @ self._Qh
        self._F = np.zeros((n, n))
        self._F[:self.n_eta, :self.n_eta] = self.Al.T
        p_max = max(n.p for n in networks)
        self._m_vl = max(0, math.ceil(math.log2(max(self.Tp * p_max, 1.0))))
        # Van Loan's block matrix [[-F^T, Qbar], [0, F]] times h, with the parts that do not
        # depend on the model filled in once
        self._h_vl = self.Tp / 2**self._m_vl
        self._M = np.zeros((2 * n, 2 * n))
        self._M[:n, n:] = self._Qbar * self._h_vl
        self._M[:self.n_eta, :self.n_eta] = -self.Al * self._h_vl
        self._M[n:n + self.n_eta, n:n + self.n_eta] = self.Al.T * self._h_vl
        self._L0T_h = self.L0.T * self._h_vl

    def F(self, A_g: np.ndarray, B_g: np.ndarray) -> np.ndarray:
        """Return the matrix of ``s = [xi; chi]``, ``s' = F s``."""
        F = self._F.copy()
        F[self.n_eta:, :self.n_eta] = B_g @ self.L0.T
        F[self.n_eta:, self.n_eta:] = A_g
        return F

    def __call__(self, A_g: np.ndarray, B_g: np.ndarray, keep: bool = False) -> Prediction:
        """Return the prediction matrices for the augmented model ``(A_g, B_g)``.

        With ``keep`` (a model fixed over a run) the square-root factor is kept for a later
        build of the same model (:data:`kept_gramian_factor`); a model that changes at every
        sample (MPC-TSF) would only fill the table.
        """
        n_chi, n_in = B_g.shape
        if n_in != self.n_in or n_chi != self.n_chi:
            raise ValueError(f"model has {n_in} input(s) and {n_chi} augmented states; the "
                             f"weights and networks are for {self.n_in} and {self.n_chi}")
        ne = self.n_eta
        if self.method == "square-root":
            S = (kept_gramian_factor if keep else gramian_factor)(self.F(A_g, B_g), self._Qh,
                                                                   self.Tp)
            R11, R12 = S[:ne, :ne], S[:ne, ne:]
            Omega = R11.T @ R11
            return Prediction(Omega=(Omega + Omega.T) / 2, Psi=R11.T @ R12, R11=R11, R12=R12,
                              K_eta=sla.solve_triangular(R11, R12), L0=self.L0)
        n, m = self.n, self._m_vl
        M = self._M.copy()
        BL, Ah = B_g @ self._L0T_h, A_g * self._h_vl  # the blocks of F h that hold the model
        M[:ne, ne:n] = -BL.T
        M[ne:n, ne:n] = -Ah.T
        M[n + ne:, n:n + ne] = BL
        M[n + ne:, n + ne:] = Ah
        E = sla.expm(M)
        Phi = E[n:, n:]
        G = Phi.T @ E[:n, n:]
        for i in range(m):
            G = G + Phi.T @ G @ Phi
            if i < m - 1:
                Phi = Phi @ Phi
        Omega = (G[:ne, :ne] + G[:ne, :ne].T) / 2
        Psi = G[:ne, ne:]
        R11, info = dpotrf(Omega, lower=0, clean=1)  # upper Cholesky factor, Omega = R11^T R11
        if info != 0:
            raise np.linalg.LinAlgError("Omega is not positive definite")
        R12 = dtrtrs(R11, Psi, lower=0, trans=1)[0]  # R11^-T Psi
        return Prediction(Omega=Omega, Psi=Psi, R11=R11, R12=R12,
                          K_eta=dtrtrs(R11, R12, lower=0)[0], L0=self.L0)


def prediction_matrices(A_g: np.ndarray, B_g: np.ndarray, Q: np.ndarray, R: np.ndarray,
                        networks: Sequence[LaguerreNetwork], Tp: float,
                        method: str = "square-root") -> Prediction:
    """Return ``Omega``, ``Psi`` (Eq. 34) and their factorization for the augmented model.

    Parameters
    ----------
    A_g, B_g
        Augmented model (Eq. 25), shapes ``(n_chi, n_chi)`` and ``(n_chi, n_in)``.
    Q, R, networks, Tp, method
        See :class:`PredictionBuilder`.
    """
    if len(networks) != B_g.shape[1]:
        raise ValueError(f"need one Laguerre network per input ({B_g.shape[1]}), "
                         f"got {len(networks)}")
    return PredictionBuilder(Q, R, networks, Tp, method)(A_g, B_g)


def phi_transpose(A_g: np.ndarray, B_g: np.ndarray, networks: Sequence[LaguerreNetwork],
                  tau: float) -> np.ndarray:
    """Return ``Phi^T(tau)`` of Eq. (32), shape ``(n_chi, n_eta)``.

    ``chi(t_i + tau) = expm(A_g tau) chi(t_i) + Phi^T(tau) eta`` (Eq. 29).
    """
    n_chi = A_g.shape[0]
    Al, L0 = stack_networks(networks)
    n_eta = Al.shape[0]
    F = np.zeros((n_eta + n_chi,) * 2)
    F[:n_eta, :n_eta] = Al.T
    F[n_eta:, :n_eta] = B_g @ L0.T
    F[n_eta:, n_eta:] = A_g
    return sla.expm(F * tau)[n_eta:, :n_eta]
