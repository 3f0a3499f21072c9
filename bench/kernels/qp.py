"""Hildreth's procedure as an MPC uses it, and the check of its answer, as kernels.

Shared by the Laguerre MPCs' compiled steps (MPC-JL, MPC-FL, MPC-TSF). The arithmetic
mirrors the Python path exactly:

:func:`hildreth_solve`
    :meth:`bench.qp.hildreth.HildrethWorkspace.solve` given the unconstrained optimum
    ``x_unc = -K_eta chi`` (Eq. 40), behind
    :func:`bench.controllers.laguerre_mpc._solve_or_fail`: the feasibility shortcut
    (``K = h - G x_unc >= 0``: one sweep, ``lam = 0``), else the compiled sweeps of
    :func:`bench.qp.hildreth_compiled.solve` (Eqs. 35-39); a solution that is not finite
    is the fallback ``eta = 0`` (the previous input kept), counted as failed.
:func:`kkt_inaccurate`
    :func:`bench.qp.problem.kkt_residuals` with ``stationarity=False`` followed by
    :func:`bench.qp.problem.is_inaccurate`: whether ``(x, lam)`` misses the QP's own
    feasibility or duality-gap test.

``info`` is an int array ``[iterations, converged, failed, pending]``; ``pending`` is 1
where the Python workspace would hand back a check (:meth:`HildrethWorkspace._checked`:
a converged solve that needed sweeps), 0 for the shortcut, a capped solve or a failure.
:func:`pending_inaccurate` is then what the sampled loop reads after the step.
"""

from __future__ import annotations

import math

from bench.kernels.base import kernel
from bench.qp import hildreth_compiled
from bench.qp.problem import GAP_TOL, KKT_TOL


@kernel
def hildreth_solve(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, x, lam, info, K):
    """Solve ``min 1/2 x'Px + q'x``, ``G x <= h`` from ``lam = 0`` into ``x``, ``lam``, ``info``.

    ``Rinv``, ``PinvGt = P^-1 G^T`` and ``H = G P^-1 G^T`` are the workspace's (Eq. 39);
    ``x_unc = -P^-1 q`` is the unconstrained optimum; ``K`` is scratch, one entry per row.
    """
    m, n = G.shape[0], x_unc.shape[0]
    info[0], info[1], info[2], info[3] = 0, 0, 0, 0
    if m:
        feasible = True
        for i in range(m):
            s = 0.0
            for j in range(n):
                s += G[i, j] * x_unc[j]
            if not h[i] - s >= 0.0:  # K.min() >= 0 (a NaN fails it)
                feasible = False
                break
        if feasible:  # the unconstrained optimum is feasible: one sweep, lam = 0
            finite = True
            for j in range(n):
                x[j] = x_unc[j]
                if not math.isfinite(x_unc[j]):
                    finite = False
            for i in range(m):
                lam[i] = 0.0
            if finite:
                info[0], info[1] = 1, 1
                return
            _fail(x, lam, info)
            return
    it, ok = hildreth_compiled.solve_into(Rinv, G, PinvGt, H, q, h, x_unc, True, max_iter,
                                          tol, x, lam, K)
    for j in range(n):
        if not math.isfinite(x[j]):
            _fail(x, lam, info)
            return
    info[0] = it
    if ok:
        info[1], info[3] = 1, 1


@kernel
def _fail(x, lam, info):
    """Write the fallback of a solve without a finite solution: ``x = 0``, ``lam = 0``, failed."""
    x[:] = 0.0
    lam[:] = 0.0
    info[0], info[1], info[2], info[3] = 0, 0, 1, 0


@kernel
def _pmax(a, b):
    """Python's ``max(a, b)``: ``a`` unless ``b > a`` (so a NaN in ``b`` is dropped)."""
    return b if b > a else a


@kernel
def _nanmax(a, b):
    """NumPy's running maximum: a NaN anywhere wins."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return b if b > a else a


@kernel
def _nanmin(a, b):
    """NumPy's running minimum: a NaN anywhere wins."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return b if b < a else a


@kernel
def kkt_inaccurate(q, G, h, x, lam):
    """Whether ``(x, lam)`` misses the QP's tests (``kkt_residuals(stationarity=False)``).

    ``primal = max(G x - h, 0) / max(1, |G x|, |h|)``, ``dual = max(-lam, 0) / max(1, |lam|)``
    and ``gap = sum |lam_i| |h_i - G_i x| / max(1, |q'x + lam'G x|, |q'x|, |h'lam|)``
    against :data:`~bench.qp.problem.KKT_TOL` and :data:`~bench.qp.problem.GAP_TOL`.
    """
    m, n = lam.shape[0], x.shape[0]
    primal = dual = gap = 0.0
    if m:
        s_min, gx_inf, h_inf = math.inf, 0.0, 0.0
        lam_min, lam_inf = math.inf, 0.0
        lam_gx, abs_gap, h_lam = 0.0, 0.0, 0.0
        for i in range(m):
            gx = 0.0
            for j in range(n):
                gx += G[i, j] * x[j]
            s = h[i] - gx
            s_min = _nanmin(s_min, s)
            gx_inf = _nanmax(gx_inf, abs(gx))
            h_inf = _nanmax(h_inf, abs(h[i]))
            lam_min = _nanmin(lam_min, lam[i])
            lam_inf = _nanmax(lam_inf, abs(lam[i]))
            lam_gx += lam[i] * gx
            abs_gap += abs(lam[i]) * abs(s)
            h_lam += h[i] * lam[i]
        qx = 0.0
        for j in range(n):
            qx += q[j] * x[j]
        primal = _pmax(0.0, -s_min) / _pmax(_pmax(1.0, gx_inf), h_inf)
        dual = _pmax(0.0, -lam_min) / _pmax(1.0, lam_inf)
        x_px = abs(qx + lam_gx)  # x'P x = -x'(q + G' lam) where stationarity holds
        gap = abs_gap / _pmax(_pmax(_pmax(1.0, x_px), abs(qx)), abs(h_lam))
    return not (_pmax(_pmax(0.0, primal), dual) <= KKT_TOL and gap <= GAP_TOL)


@kernel
def pending_inaccurate(info, q, G, h, x, lam):
    """Whether the last solve, if it is one to check (``info[3]``), missed the QP's tests."""
    if info[3] == 0:
        return False
    return kkt_inaccurate(q, G, h, x, lam)
