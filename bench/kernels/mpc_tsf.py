r"""MPC-TSF's per-sample kernel: the fuzzy model blended, Omega and Psi rebuilt, Hildreth.

The arithmetic of :class:`bench.controllers.mpc_tsf.MpcTsf`'s ``step``, in the same
order: the rules' augmented models (Eq. 25) are blended with the weights at ``x``
(Eqs. 14-15), ``chi = [x'; e]`` is formed, ``Omega`` and ``Psi`` (Eq. 34) are rebuilt by
Van Loan's block exponential doubled ``m`` times
(:class:`~bench.controllers.laguerre.PredictionBuilder`, ``gramian = "van-loan"``), and
the Laguerre MPC's step on ``u`` itself is taken
(:meth:`~bench.controllers.laguerre_mpc.LaguerreMPC.input_step`): the closed form
without bounds, else Hildreth's procedure (:func:`bench.qp.hildreth_compiled.solve`) on
the rows ``M_bar eta <= gamma_bar`` (Eqs. 30-31), then the shared saturation.

Nothing is cached between samples, as the paper compares: every step pays for the
exponential, the doubling, the Cholesky factor and the triangular solves.

The exponential is :func:`expm`, a scaling-and-squaring Padé approximant in numba
(Higham 2005, orders 3 to 13); scipy's ``expm`` (Al-Mohy and Higham 2009) called through
``numba.objmode`` is :func:`expm_scipy`. Both were measured; the Padé is the faster
(see :data:`EXPM`).

How closely it agrees with the Python step: to 1e-14 on the joint, whose models give
``cond(Omega)`` near 30; to a few 1e-8 on the arm, where ``cond(Omega)`` is near 1.7e9 and
a relative change of 1e-16 in the exponential alone moves the Python step's ``u`` by
1e-9 to 5e-9 (``tests/test_kernel_mpc_tsf.py``).

numba keys a compiled function by the identity of a function it is handed, so
:func:`step` (handed the plant's ``ts_memberships``) is compiled again in every process
(about 10 s here: LLVM optimises it together with what it calls); the work is in
:func:`step_blended`, compiled once and cached on disk.

``data`` is made by :meth:`bench.controllers.mpc_tsf.MpcTsf.kernel`, in the order of
:data:`DATA`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla
from numba import objmode

from bench.kernels import qp
from bench.kernels.base import kernel, template
from bench.qp.hildreth_compiled import solve as hildreth_solve

#: The entries of ``data``, in order.
DATA = ("fpar", "ipar", "W", "h", "flat", "M0", "M", "E", "L0T_h", "L0T", "M_bar",
        "row_input", "row_sign", "u_min", "u_max", "u_prev", "last_q", "last_h", "last_x",
        "last_lam", "last")

# Padé coefficients b_0 .. b_m (Higham 2005, Table 2.3) and the largest 1-norms theta_m
_B3 = np.array([120.0, 60.0, 12.0, 1.0])
_B5 = np.array([30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0])
_B7 = np.array([17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0])
_B9 = np.array([17643225600.0, 8821612800.0, 2075673600.0, 302702400.0, 30270240.0,
                2162160.0, 110880.0, 3960.0, 90.0, 1.0])
_B13 = np.array([64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
                 1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
                 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0])
_THETA = (1.495585217958292e-2, 2.539398330063230e-1, 9.504178996162932e-1,
          2.097847961257068e0, 5.371920351148152e0)


@kernel
def _norm1(A):
    """Return the 1-norm (largest column sum of magnitudes)."""
    best = 0.0
    for j in range(A.shape[1]):
        s = 0.0
        for i in range(A.shape[0]):
            s += abs(A[i, j])
        if s > best:
            best = s
    return best


@kernel
def _pade_low(A, A2, b):
    """``(U, V)`` of the Padé approximant of order 3, 5, 7 or 9 (``len(b) - 1``)."""
    n = A.shape[0]
    m = b.shape[0] - 1
    eye = np.eye(n)
    U = b[1] * eye
    V = b[0] * eye
    P = eye
    for k in range(1, (m - 1) // 2 + 1):
        P = np.dot(P, A2)
        U = U + b[2 * k + 1] * P
        V = V + b[2 * k] * P
    return np.dot(A, U), V


@kernel
def expm(A, out):
    """Write ``expm(A)`` into ``out``: scaling and squaring with a Padé approximant.

    Higham's (2005) choice of order: the lowest of 3, 5, 7, 9 whose ``theta_m`` bounds
    ``||A||_1``, else order 13 on ``A / 2^s`` with ``||A||_1 / 2^s <= theta_13``.
    """
    n = A.shape[0]
    nrm = _norm1(A)
    A2 = np.dot(A, A)
    s = 0
    if nrm <= _THETA[0]:
        U, V = _pade_low(A, A2, _B3)
    elif nrm <= _THETA[1]:
        U, V = _pade_low(A, A2, _B5)
    elif nrm <= _THETA[2]:
        U, V = _pade_low(A, A2, _B7)
    elif nrm <= _THETA[3]:
        U, V = _pade_low(A, A2, _B9)
    else:
        s = max(0, int(math.ceil(math.log2(nrm / _THETA[4])))) if nrm > 0.0 else 0
        sc = 2.0 ** -s
        As = A * sc
        B2 = A2 * (sc * sc)
        B4 = np.dot(B2, B2)
        B6 = np.dot(B2, B4)
        b = _B13
        eye = np.eye(n)
        U = np.dot(As, np.dot(B6, b[13] * B6 + b[11] * B4 + b[9] * B2)
                   + b[7] * B6 + b[5] * B4 + b[3] * B2 + b[1] * eye)
        V = (np.dot(B6, b[12] * B6 + b[10] * B4 + b[8] * B2)
             + b[6] * B6 + b[4] * B4 + b[2] * B2 + b[0] * eye)
    R = np.ascontiguousarray(np.linalg.solve(V - U, V + U))
    for _ in range(s):
        R = np.dot(R, R)
    out[:, :] = R


@kernel
def expm_scipy(A, out):
    """Write ``expm(A)`` into ``out`` by :func:`scipy.linalg.expm`, through ``objmode``."""
    with objmode():
        out[:, :] = sla.expm(A)


#: The exponential the step uses. Measured (median of 2000 steps along a closed loop, one
#: BLAS thread, a shared 2-core machine): with the Padé the step took 105 µs on the joint
#: (20 x 20 block matrix) and 262-284 µs on the arm (40 x 40); with scipy's ``expm`` through
#: ``objmode`` 190-199 µs and 408-522 µs (the Python step: 376-385 and 507-571 µs). It is
#: not more accurate either: with scipy's exponential (bit for bit that of the Python step)
#: and a hand-written Cholesky the arm's ``u`` was 6e-8 apart, with the Padé 4e-8; the
#: factor is now LAPACK's (bit for bit that of the Python step) and the Padé leaves 5e-8 on
#: an ``Omega`` with ``cond`` near 1.7e9.
EXPM = expm


@kernel
def _solve_upper_t(R, B, X):
    """Write ``R^-T B`` into ``X`` (forward substitution on the lower ``R^T``)."""
    n = R.shape[0]
    for c in range(B.shape[1]):
        for i in range(n):
            t = B[i, c]
            for k in range(i):
                t -= R[k, i] * X[k, c]
            X[i, c] = t / R[i, i]


@kernel
def _solve_upper(R, B, X):
    """Write ``R^-1 B`` into ``X`` (back substitution)."""
    n = R.shape[0]
    for c in range(B.shape[1]):
        for i in range(n - 1, -1, -1):
            t = B[i, c]
            for k in range(i + 1, n):
                t -= R[i, k] * X[k, c]
            X[i, c] = t / R[i, i]


@template
def step(ts_memberships, t, x, r, p, data, u_cmd, u_raw, v, stats):
    """Take one sample of MPC-TSF; return 0, or 1 when ``Omega`` is not positive definite.

    The rules' weights at ``x``, then :func:`step_blended`. (Kept this thin: numba keys
    the compiled ``step`` by the identity of the plant's function it is handed, so it
    is compiled again in every process; ``step_blended`` is compiled once and cached.)
    """
    ts_memberships(x, p, data[0][0], data[3])
    return step_blended(x, r, data, u_cmd, u_raw, v, stats)


@kernel
def step_blended(x, r, data, u_cmd, u_raw, v, stats):
    """Take the step once the weights ``h`` of the rules at ``x`` are in ``data``."""
    (fpar, ipar, W, h, flat, M0, M, E, L0T_h, L0T, M_bar, row_input, row_sign, u_min,
     u_max, u_prev, last_q, last_h, last_x, last_lam, last) = data
    h_vl, dt, tol = fpar[1], fpar[2], fpar[3]
    m_vl, max_iter, n_chi, n_in = ipar[0], ipar[1], ipar[2], ipar[3]
    n_eta = L0T.shape[1]
    n = n_eta + n_chi
    n_x = x.shape[0]
    last[0] = 0
    # the rules blended at x (Eqs. 14-15), augmented (Eq. 25)
    flat[:] = np.dot(h, W)
    na = n_chi * n_chi
    A_g = flat[:na].reshape((n_chi, n_chi))
    B_g = flat[na:na + n_chi * n_in].reshape((n_chi, n_in))
    xa = np.zeros(n_chi)
    xa[:n_x] = x
    ra = np.zeros(n_chi)
    ra[n_x:] = r
    chi = np.dot(A_g, xa) + np.dot(B_g, u_prev) - ra
    # Van Loan's block matrix of F h, the exponential and the doubling (Eq. 34)
    BL = np.dot(B_g, L0T_h)
    Ah = A_g * h_vl
    M[:, :] = M0
    M[:n_eta, n_eta:n] = -BL.T
    M[n_eta:n, n_eta:n] = -Ah.T
    M[n + n_eta:, n:n + n_eta] = BL
    M[n + n_eta:, n + n_eta:] = Ah
    EXPM(M, E)
    Phi = np.ascontiguousarray(E[n:, n:])
    G = np.dot(np.ascontiguousarray(Phi.T), np.ascontiguousarray(E[:n, n:]))
    for i in range(m_vl):
        PhiT = np.ascontiguousarray(Phi.T)
        G = G + np.dot(np.dot(PhiT, G), Phi)
        if i < m_vl - 1:
            Phi = np.dot(Phi, Phi)
    Omega = (G[:n_eta, :n_eta] + G[:n_eta, :n_eta].T) / 2
    Psi = np.ascontiguousarray(G[:n_eta, n_eta:])
    try:  # LAPACK's potrf, as the Python step's dpotrf: the same factor, bit for bit
        R11 = np.ascontiguousarray(np.linalg.cholesky(Omega).T)
    except Exception:  # noqa: BLE001 - numba raises LinAlgError: not positive definite
        return 1
    R12 = np.empty((n_eta, n_chi))
    _solve_upper_t(R11, Psi, R12)
    K_eta = np.empty((n_eta, n_chi))
    _solve_upper(R11, R12, K_eta)
    # the step on u (LaguerreMPC.input_step)
    n_rows = M_bar.shape[0]
    udot = np.empty(n_in)
    if n_rows:
        q = np.dot(Psi, chi)
        hq = np.empty(n_rows)
        for k in range(n_rows):
            j = row_input[k]
            hq[k] = u_max[j] - u_prev[j] if row_sign[k] > 0 else u_prev[j] - u_min[j]
        x_unc = -np.dot(K_eta, chi)
        K = hq - np.dot(M_bar, x_unc)
        feasible = True
        for k in range(n_rows):
            if not K[k] >= 0.0:  # numpy's min: a NaN makes it infeasible
                feasible = False
        if feasible:
            eta, it, ok = x_unc.copy(), 1, True
        else:
            Rinv = np.empty((n_eta, n_eta))
            _solve_upper(R11, np.eye(n_eta), Rinv)
            Y = np.dot(np.ascontiguousarray(Rinv.T), np.ascontiguousarray(M_bar.T))
            PinvGt = np.dot(Rinv, Y)
            Ha = np.dot(np.ascontiguousarray(Y.T), Y)
            eta, lam, it, ok = hildreth_solve(Rinv, M_bar, PinvGt, Ha, q, hq, x_unc, True,
                                              max_iter, tol)
            if ok:
                last[0] = 1
                last_q[:] = q
                last_h[:] = hq
                last_x[:] = eta
                last_lam[:] = lam
        failed = False
        for k in range(n_eta):
            if not math.isfinite(eta[k]):
                failed = True
        if failed:  # the fallback: eta = 0, the previous input kept
            last[0] = 0
            eta[:] = 0.0
            it, ok = 0, False
        udot[:] = np.dot(L0T, eta)
        stats[0], stats[1], stats[2] = it, 1 if ok else 0, 1 if failed else 0
    else:
        udot[:] = -np.dot(np.dot(L0T, K_eta), chi)
        stats[0], stats[1], stats[2] = 0, 1, 0
    stats[3] = 0
    for j in range(n_in):
        ur = u_prev[j] + dt * udot[j]
        u_raw[j] = ur
        uc = ur if ur > u_min[j] else u_min[j]  # np.minimum(np.maximum(u, lo), hi)
        uc = uc if uc < u_max[j] else u_max[j]
        if math.isnan(ur):
            uc = ur
        u_cmd[j] = uc
        u_prev[j] = uc
        v[j] = np.nan
    return 0


@kernel
def check(data):
    """Whether the last QP missed its own test (``kkt_residuals(stationarity=False)``).

    Only a converged Hildreth solve with active rows is checked, as on the Python engine.
    """
    M_bar = data[10]
    q, hq, x, lam, last = data[16], data[17], data[18], data[19], data[20]
    if last[0] == 0:
        return False
    return qp.kkt_inaccurate(q, M_bar, hq, x, lam)
