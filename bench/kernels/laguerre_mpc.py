"""The Laguerre MPC's input step as a kernel (MPC-JL; MPC-TSF's once its model is set).

The same arithmetic, in the same order, as
:meth:`bench.controllers.laguerre_mpc.LaguerreMPC.input_step` for an MPC acting on ``u``
itself: with bound rows, ``q = Psi chi``, ``gamma_bar`` of Eq. (31) from ``u(t_i - dt)``,
``x_unc = -K_eta chi`` and Hildreth (:func:`bench.kernels.qp.hildreth_solve`), the rate
``u'(0) = L0^T eta``; without rows the closed form ``u'(0) = -K_mpc chi`` (Eq. 40). Then
``u = u(t_i - dt) + dt u'(0)`` and the shared saturation. ``lag`` is :func:`pack`'s tuple.
"""

from __future__ import annotations

import numpy as np

from bench.kernels import qp
from bench.kernels.base import kernel


def pack(mpc, bounds) -> tuple:
    """Return the tuple :func:`input_step` takes for ``mpc`` (a model set, Hildreth's back end).

    The workspace's factor and row products are made here (``P^-1 G^T``, ``H``), as its first
    constrained solve would make them.
    """
    f = np.ascontiguousarray
    ws, pred = mpc.workspace, mpc.pred
    ws._prepare_rows()
    lo, hi = bounds.arrays
    n_eta, m = pred.K_eta.shape[0], ws.G.shape[0]
    return (f(pred.K_mpc), f(pred.K_eta), f(pred.Psi), f(mpc._L0T), ws.G, f(ws._Rinv),
            ws._PinvGt, ws._Ha, np.array(mpc._row_input, np.int64),
            np.array(mpc._row_sign, float), f(lo, float), f(hi, float),
            np.zeros(n_eta), np.zeros(m), np.zeros(n_eta),  # q, h, x_unc
            np.zeros(n_eta), np.zeros(m), np.zeros(4, np.int64),  # eta, lam, info
            np.array([float(mpc.dt), float(ws.tol)]), np.array([ws.max_iter], np.int64),
            np.zeros(m))  # scratch of the sweeps


@kernel
def linear_terms(Psi, K_eta, chi, q, x_unc):
    """Write the QP's ``q = Psi chi`` and its unconstrained optimum ``x_unc = -K_eta chi``."""
    for k in range(q.shape[0]):
        s = 0.0
        for j in range(chi.shape[0]):
            s += Psi[k, j] * chi[j]
        q[k] = s
        s = 0.0
        for j in range(chi.shape[0]):
            s += K_eta[k, j] * chi[j]
        x_unc[k] = -s


@kernel
def input_step(lag, chi, u_prev, u_cmd, u_raw, stats):
    """``u(t_i)`` from ``chi`` and ``u(t_i - dt)``: the QP's rate (or Eq. 40's), saturated.

    Writes ``u_cmd``, ``u_raw`` and ``stats[:3]``; ``u_prev`` is left as it was.
    """
    (K_mpc, K_eta, Psi, L0T, G, Rinv, PinvGt, H, row_input, row_sign, lo, hi,
     q, h, x_unc, eta, lam, info, consts, iconsts, K) = lag
    dt = consts[0]
    n_u, n_eta, n_chi, m = L0T.shape[0], K_eta.shape[0], chi.shape[0], G.shape[0]
    if m:
        linear_terms(Psi, K_eta, chi, q, x_unc)
        for i in range(m):  # gamma_bar of Eq. (31)
            a = row_input[i]
            h[i] = hi[a] - u_prev[a] if row_sign[i] > 0 else u_prev[a] - lo[a]
        qp.hildreth_solve(Rinv, G, PinvGt, H, q, h, x_unc, iconsts[0], consts[1], eta, lam,
                          info, K)
        for i in range(n_u):  # u'(0) = L0^T eta
            s = 0.0
            for k in range(n_eta):
                s += L0T[i, k] * eta[k]
            u_raw[i] = u_prev[i] + dt * s
        stats[0], stats[1], stats[2] = info[0], info[1], info[2]
    else:
        info[3] = 0
        for i in range(n_u):  # u'(0) = -K_mpc chi (Eq. 40)
            s = 0.0
            for j in range(n_chi):
                s += K_mpc[i, j] * chi[j]
            u_raw[i] = u_prev[i] + dt * -s
        stats[0], stats[1], stats[2] = 0, 1, 0
    for i in range(n_u):  # the shared saturation
        u = u_raw[i]
        c = u if u > lo[i] or u != u else lo[i]
        u_cmd[i] = c if c < hi[i] or c != c else hi[i]


@kernel
def check(lag):
    """Whether the QP of the last :func:`input_step`, if one to check, missed its tests."""
    (K_mpc, K_eta, Psi, L0T, G, Rinv, PinvGt, H, row_input, row_sign, lo, hi,
     q, h, x_unc, eta, lam, info, consts, iconsts, K) = lag
    return qp.pending_inaccurate(info, q, G, h, eta, lam)
