"""MPC-FL's per-sample kernel (Section 3): chi, the v-bounds, Hildreth's QP, v and u.

The same steps, in the same order, as :meth:`bench.controllers.mpc_fl.MpcFl.step` with
Hildreth's procedure: ``chi = [z'; y - r]`` (Eq. 20) with ``z' = A z + B v(t_i - dt)``
gathered by index from ``[z, v]``; without bounds the closed form ``v' = -K_mpc chi``
(Eq. 40) and ``u = alpha + beta v`` by the plant's ``fl_input``; with bounds on one input the
v-bounds of Eq. (17) and the rows ``M_bar eta <= gamma_bar`` of Eqs. (30-31); with several
inputs the exact coupled rows of :meth:`~bench.controllers.mpc_fl.MpcFl.coupled_rows`. The
QP is solved from the unconstrained optimum ``-K_eta chi``: when it meets the rows it is the
answer (one sweep), else Hildreth's sweeps (:func:`bench.kernels.qp.hildreth_solve`).

``data`` is made by :func:`data`; its last entries hold the last QP for :func:`check`.
"""

from __future__ import annotations

import numpy as np

from bench.kernels import observer, qp
from bench.kernels.base import ControllerKernel, kernel, template
from bench.kernels.laguerre_mpc import linear_terms

#: Why a step failed, by its return code - 1.
FAILURES = ("beta has a zero on its diagonal: the linearizing law is singular",)


def data(ctrl) -> tuple:
    """Return the kernel's data for an :class:`~bench.controllers.mpc_fl.MpcFl` after ``reset``."""
    mpc, pred = ctrl.mpc, ctrl.mpc.pred
    ws = getattr(mpc, "workspace", None)
    n_eta, m = pred.L0.shape
    n_chi = pred.Psi.shape[1]
    general = ctrl._coupled or getattr(ctrl, "_horizon", None) is not None  # S-picked rows
    G = np.ascontiguousarray(mpc.M_bar) if not general else \
        np.zeros((ctrl._row_select.shape[0], n_eta))
    Rinv = np.ascontiguousarray(ws._Rinv) if ws is not None and hasattr(ws, "_Rinv") else \
        np.zeros((n_eta, n_eta))
    Y = Rinv.T @ G.T
    PinvGt, H = np.ascontiguousarray(Rinv @ Y), np.ascontiguousarray(Y.T @ Y)
    qp = mpc.qp_options
    f = np.array([ctrl.dt, float(qp.get("tol", 1e-10))])
    i = np.array([int(qp.get("max_iter", 38)), int(ctrl._constrained), int(ctrl._coupled)],
                 dtype=np.int64)
    rows = G.shape[0]
    lo, hi = ctrl.bounds.arrays
    c = np.ascontiguousarray
    return (c(pred.Psi), c(pred.K_eta), c(pred.K_mpc), c(mpc._L0T), Rinv, G, PinvGt, H,
            np.array(mpc._row_input, dtype=np.int64), np.array(mpc._row_sign, dtype=float),
            c(ctrl._row_select), c(ctrl._row_bound, dtype=float),
            np.array(ctrl._zdot_src, dtype=np.int64), np.array(ctrl._y_src, dtype=np.int64),
            ctrl.v.astype(float).copy(), f, i, lo.copy(), hi.copy(),
            np.zeros(len(ctrl._zdot_src)), np.zeros(n_chi), np.zeros(m), np.zeros((m, m)),
            np.zeros(rows), np.zeros(n_eta), np.zeros(n_eta), np.zeros(n_eta),
            np.zeros(rows), np.zeros(4, dtype=np.int64), np.zeros(rows)) + \
        _horizon_data(ctrl) + _observer_data(ctrl, m)


def _observer_data(ctrl, m: int) -> tuple:
    """Return the observers' arrays: data's entries 46 to 54 (``observer.kernel_data``)."""
    from bench.controllers.observer import kernel_data

    return kernel_data(getattr(ctrl, "_obs", None), m, getattr(ctrl, "_v_app", None))


def _horizon_data(ctrl) -> tuple:
    """Return the data of the bounds along the horizon (:mod:`bench.controllers.horizon`).

    Empty arrays when the bounds are on the first sample only; the last entry is
    ``[on, last]``, ``last`` saying whether the last QP solved had the points' rows.
    """
    hz = getattr(ctrl, "_horizon", None)
    n_eta, m = ctrl.mpc.pred.L0.shape
    n_z, rows0, S = len(ctrl._zdot_src), ctrl._row_select.shape[0], ctrl._row_select
    if hz is None or not ctrl._constrained:
        ZV, EF = np.zeros((0, 0, 0)), np.zeros((0, 0, 0))
        rows_h = 0
    else:  # [z; v] at each point: [Z; V] w + [E; F] eta (horizon.prepare)
        Z, E, V, F = hz
        ZV = np.ascontiguousarray(np.concatenate((Z, V), axis=1), dtype=float)
        EF = np.ascontiguousarray(np.concatenate((E, F), axis=1), dtype=float)
        rows_h = rows0 * (Z.shape[0] + 1)
    on = int(hz is not None and ctrl._constrained)
    work = (np.zeros(n_z + m), np.zeros(n_z), np.zeros(m), np.zeros((m, n_z)),
            np.zeros((m, n_eta)))
    return (ZV, EF, ctrl._eta.astype(float).copy(), np.zeros((rows_h, n_eta)),
            np.zeros(rows_h), np.zeros((n_eta, rows_h)), np.zeros((rows_h, rows_h)),
            np.zeros(rows_h), np.zeros(rows_h), np.zeros(n_z + m), work, np.zeros(m),
            np.zeros((m, m)), np.array([on, 0], dtype=np.int64),
            np.array([int(np.flatnonzero(r)[0]) for r in S], dtype=np.int64),
            np.array([r[np.flatnonzero(r)[0]] for r in S], dtype=float))


@template
def step(fl_state, linearizing_law, fl_input, fl_state_inverse, fl_input_jacobian, t, x, r, p,
         data, u_cmd, u_raw, v_out, stats):
    """Return 0 and write ``u``, ``v`` and the QP's counts for this sample (see the module)."""
    (Psi, K_eta, K_mpc, L0T, Rinv, G, PinvGt, H, row_input, row_sign, S, row_bound,
     zdot_src, y_src, v, f, i, u_min, u_max, z, chi, alpha, beta, h, q, x_unc, eta, lam,
     info, K) = data[:30]
    (ZV, EF, eta_prev, Gh, hh, PGh, Hh, lam_h, K_h, w, work, alpha_j, beta_j, hz, sel_input,
     sel_sign) = data[30:46]
    o_sizes, o_Phi, o_Gam, o_L, o_mean, o_state, sig, v_app, o_pred = data[46:]
    dt, tol = f[0], f[1]
    max_iter, constrained, coupled = i[0], i[1], i[2]
    m, n_z, n_chi, n_eta, rows = v.shape[0], z.shape[0], chi.shape[0], eta.shape[0], h.shape[0]
    observed = o_sizes[0, 0] != 0
    fl_state(x, p, z)
    if observed:  # z <- the observers' z_hat, and their sigma_bar (controllers.observer)
        observer.observe(z, o_sizes, o_Phi, o_Gam, o_L, o_mean, o_state, sig, v_app, o_pred)
    for j in range(n_z):  # z' = A z + B v, gathered by index from [z, v]
        s = zdot_src[j]
        chi[j] = z[s] if s < n_z else v[s - n_z]
    for k in range(y_src.shape[0]):  # e = y - r
        s = y_src[k]
        chi[n_z + k] = (z[s] if s < n_z else v[s - n_z]) - r[k]
    stats[0], stats[1], stats[2], stats[3] = 0, 1, 0, 0
    info[3] = 0  # no QP to check
    if constrained == 0:  # v' = -K_mpc chi (Eq. 40)
        for k in range(m):
            s = 0.0
            for j in range(n_chi):
                s += K_mpc[k, j] * chi[j]
            v[k] = v[k] + dt * -s
        if observed:
            for k in range(m):
                v_app[k] = v[k] - sig[k]
            fl_input(x, v_app, p, u_cmd)
        else:
            fl_input(x, v, p, u_cmd)
    else:
        linearizing_law(x, p, alpha, beta)
        if observed:  # v - sigma_bar applied: alpha - beta sigma_bar in the bounds and in u
            for k in range(m):
                s = 0.0
                for j in range(m):
                    s += beta[k, j] * sig[j]
                alpha[k] = alpha[k] - s
        if hz[0] != 0:  # the bounds at points of the prediction too (controllers.horizon)
            _first_rows(S, row_bound, L0T, alpha, beta, v, dt, G, h)
            _point_rows(fl_state_inverse, linearizing_law, fl_input_jacobian, p, z, v, sel_input,
                        sel_sign, row_bound, ZV, EF, eta_prev, G, h, Gh, hh, w, work, alpha_j,
                        beta_j)
            linear_terms(Psi, K_eta, chi, q, x_unc)
            _solve_rows(Rinv, Gh, PGh, Hh, q, hh, x_unc, max_iter, tol, eta, lam_h, info, K_h)
            hz[1] = 1
            if info[1] == 0:  # the points' rows contradict: the first sample's alone
                _solve_rows(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, eta, lam, info, K)
                hz[1] = 0
                stats[3] = 1
            for j in range(n_eta):
                eta_prev[j] = eta[j]
        else:
            if coupled != 0:  # the exact rows of MpcFl.coupled_rows: G = S T, h = b - S w
                _first_rows(S, row_bound, L0T, alpha, beta, v, dt, G, h)
            else:
                for k in range(m):  # the v-bounds of Eq. (17), then gamma_bar (Eq. 31)
                    d = beta[k, k]
                    if d == 0.0:
                        return 1
                    lo = (u_min[k] - alpha[k]) / d
                    hi = (u_max[k] - alpha[k]) / d
                    if d < 0.0:
                        lo, hi = hi, lo
                    for a in range(rows):
                        if row_input[a] == k:
                            h[a] = hi - v[k] if row_sign[a] > 0 else v[k] - lo
            linear_terms(Psi, K_eta, chi, q, x_unc)
            if coupled != 0:  # the rows changed with the state
                _solve_rows(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, eta, lam, info, K)
            else:  # the box rows M_bar: their dual matrices made once per run
                qp.hildreth_solve(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, eta, lam,
                                  info, K)
        stats[0], stats[1], stats[2] = info[0], info[1], info[2]
        for k in range(m):  # v(t_i) = v(t_i - dt) + dt L0^T eta
            s = 0.0
            for j in range(n_eta):
                s += L0T[k, j] * eta[j]
            v[k] = v[k] + dt * s
        for k in range(m):  # u = alpha + beta v (Eq. 6)
            s = 0.0
            for j in range(m):
                s += beta[k, j] * v[j]
            u_cmd[k] = alpha[k] + s
    for k in range(m):
        u_raw[k] = u_cmd[k]
        v_out[k] = v[k]
    if observed:
        for k in range(m):
            v_out[k] = v[k] - sig[k]
            v_app[k] = v_out[k]
    return 0


@kernel
def _first_rows(S, row_bound, L0T, alpha, beta, v, dt, G, h):
    """Write the first sample's rows of :meth:`MpcFl.coupled_rows`: ``G = S T``, ``h = b - S w``."""
    m, n_eta = v.shape[0], L0T.shape[1]
    for a in range(G.shape[0]):
        for b in range(n_eta):
            s = 0.0
            for k in range(m):  # (S T)[a, b] with T = dt beta L0^T
                bl = 0.0
                for j in range(m):
                    bl += beta[k, j] * L0T[j, b]
                s += S[a, k] * (dt * bl)
            G[a, b] = s
        s = 0.0
        for k in range(m):  # S w with w = alpha + beta v
            bv = 0.0
            for j in range(m):
                bv += beta[k, j] * v[j]
            s += S[a, k] * (alpha[k] + bv)
        h[a] = row_bound[a] - s


@template
def _point_rows(fl_state_inverse, linearizing_law, fl_input_jacobian, p, z, v, sel_input,
                sel_sign, row_bound, ZV, EF, eta_prev, G, h, Gh, hh, w, work, alpha_j, beta_j):
    """Write the first rows and then each point's into ``(Gh, hh)`` (:func:`horizon.rows`).

    ``work`` holds the scratch: ``[z_bar; v_bar], x, u_bar`` (vectors) and ``D, T``
    (matrices), see :func:`_horizon_data`. ``D`` is the plant's ``fl_input_jacobian`` (a
    compiled form of the points needs one).
    """
    zv_bar, xs, u_bar, D, T = work
    n_z, m, rows0, n_eta = z.shape[0], v.shape[0], G.shape[0], G.shape[1]
    z_bar, v_bar = zv_bar[:n_z], zv_bar[n_z:]
    for a in range(rows0):
        for b in range(n_eta):
            Gh[a, b] = G[a, b]
        hh[a] = h[a]
    for k in range(n_z):
        w[k] = z[k]
    for k in range(m):
        w[n_z + k] = v[k]
    for jp in range(ZV.shape[0]):
        for a in range(n_z + m):  # [z; v] that the previous optimum predicts there
            s = 0.0
            for b in range(n_z + m):
                s += ZV[jp, a, b] * w[b]
            for b in range(n_eta):
                s += EF[jp, a, b] * eta_prev[b]
            zv_bar[a] = s
        fl_state_inverse(z_bar, p, xs)
        linearizing_law(xs, p, alpha_j, beta_j)
        fl_input_jacobian(z_bar, v_bar, p, D)  # D = du/dz
        for k in range(m):  # T = D E_j + beta_bar F_j
            for b in range(n_eta):
                s = 0.0
                for c in range(n_z):
                    s += D[k, c] * EF[jp, c, b]
                for j in range(m):
                    s += beta_j[k, j] * EF[jp, n_z + j, b]
                T[k, b] = s
        for k in range(m):  # u_bar = alpha_bar + beta_bar v_bar, less T eta_bar
            s = alpha_j[k]
            for j in range(m):
                s += beta_j[k, j] * v_bar[j]
            for b in range(n_eta):
                s -= T[k, b] * eta_prev[b]
            u_bar[k] = s
        for a in range(rows0):  # S picks one input's row, signed: S T and b - S (...)
            r, k, sg = rows0 * (jp + 1) + a, sel_input[a], sel_sign[a]
            for b in range(n_eta):
                Gh[r, b] = sg * T[k, b]
            hh[r] = row_bound[a] - sg * u_bar[k]


@template
def no_jacobian(z, v, p, D):
    """Stand in for a plant's ``fl_input_jacobian`` where the points are off (never called)."""
    D[:, :] = 0.0


@kernel
def _solve_rows(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, eta, lam, info, K):
    """Hildreth's procedure on rows that change with the state (their dual matrices first).

    ``P^-1 G^T = Rinv Y`` and ``H = Y^T Y`` with ``Y = Rinv^T G^T``, made only when the
    unconstrained optimum misses the rows (the sweeps need them then).
    """
    if not _feasible(G, h, x_unc):
        Y = Rinv.T @ G.T
        PG = Rinv @ Y
        HH = Y.T @ Y
        for a in range(PinvGt.shape[0]):
            for b in range(PinvGt.shape[1]):
                PinvGt[a, b] = PG[a, b]
        for a in range(H.shape[0]):
            for b in range(H.shape[1]):
                H[a, b] = HH[a, b]
    qp.hildreth_solve(Rinv, G, PinvGt, H, q, h, x_unc, max_iter, tol, eta, lam, info, K)


@kernel
def _feasible(G, h, x):
    """Whether ``G x <= h`` holds (a NaN fails it)."""
    for a in range(G.shape[0]):
        s = 0.0
        for b in range(x.shape[0]):
            s += G[a, b] * x[b]
        if not h[a] - s >= 0.0:
            return False
    return True


@kernel
def check(data):
    """Whether the last step's QP (if it needed Hildreth's sweeps) missed its own tests."""
    G, h, q, eta, lam, info = data[5], data[23], data[24], data[26], data[27], data[28]
    if data[43][1] != 0:  # the last QP had the points' rows
        return qp.pending_inaccurate(info, q, data[33], data[34], eta, data[37])
    return qp.pending_inaccurate(info, q, G, h, eta, lam)


def controller_kernel(ctrl) -> ControllerKernel:
    """Return the compiled form of an :class:`~bench.controllers.mpc_fl.MpcFl` after ``reset``."""
    # the points' inverse of z and du/dz, or stand-ins of the same signatures (not called):
    # a plant without them keeps its compiled form for the paper's bounds
    points = ("fl_state_inverse", "fl_input_jacobian") if getattr(
        ctrl, "_horizon", None) is not None else ("fl_state", no_jacobian)
    return ControllerKernel(step, data(ctrl), ("fl_state", "linearizing_law", "fl_input",
                                               *points),
                            holds_v=True, check=check, failures=FAILURES)
