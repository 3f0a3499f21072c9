"""MPC-FL's per-sample kernel (Section 3): chi, the v-bounds, Hildreth's QP, v and u.

The same steps, in the same order, as :meth:`bench.controllers.mpc_fl.MpcFl.step` with
Hildreth's procedure: ``chi = [z'; y - r]`` (Eq. 20) with ``z' = A z + B v(t_i - dt)``
gathered by index from ``[z, v]``; without bounds the closed form ``v' = -K_mpc chi``
(Eq. 40) and ``u = alpha + beta v`` by the plant's ``fl_input``; with bounds on one input the
v-bounds of Eq. (17) and the rows ``M_bar eta <= gamma_bar`` of Eqs. (30-31); with several
inputs the exact coupled rows of :meth:`~bench.controllers.mpc_fl.MpcFl.coupled_rows`. The
QP is solved from the unconstrained optimum ``-K_eta chi``: when it meets the rows it is the
answer (one sweep), else Hildreth's sweeps (:func:`bench.qp.hildreth_compiled.solve`).

``data`` is made by :func:`data`; its last entries hold the last QP for :func:`check`.
"""

from __future__ import annotations

import math

import numpy as np

from bench.kernels.base import ControllerKernel, kernel, template
from bench.kernels.qp import kkt_inaccurate
from bench.qp.hildreth_compiled import solve as hildreth_solve

#: Why a step failed, by its return code - 1.
FAILURES = ("beta has a zero on its diagonal: the linearizing law is singular",)


def data(ctrl) -> tuple:
    """Return the kernel's data for an :class:`~bench.controllers.mpc_fl.MpcFl` after ``reset``."""
    mpc, pred = ctrl.mpc, ctrl.mpc.pred
    ws = getattr(mpc, "workspace", None)
    n_eta, m = pred.L0.shape
    n_chi = pred.Psi.shape[1]
    G = np.ascontiguousarray(mpc.M_bar) if not ctrl._coupled else \
        np.zeros((ctrl._row_select.shape[0], n_eta))
    Rinv = np.ascontiguousarray(ws._Rinv) if ws is not None and hasattr(ws, "_Rinv") else \
        np.zeros((n_eta, n_eta))
    Y = Rinv.T @ G.T
    PinvGt, H = np.ascontiguousarray(Rinv @ Y), np.ascontiguousarray(Y.T @ Y)
    qp = mpc.qp_options
    f = np.array([ctrl.dt, float(qp.get("tol", 1e-10))])
    i = np.array([int(qp.get("max_iter", 38)), int(ctrl._constrained), int(ctrl._coupled),
                  0], dtype=np.int64)
    rows = G.shape[0]
    lo, hi = ctrl.bounds.arrays
    return (np.ascontiguousarray(pred.Psi), np.ascontiguousarray(pred.K_eta),
            np.ascontiguousarray(pred.K_mpc), np.ascontiguousarray(mpc._L0T), Rinv, G,
            PinvGt, H, np.array(mpc._row_input, dtype=np.int64),
            np.array(mpc._row_sign, dtype=float), np.ascontiguousarray(ctrl._row_select),
            np.ascontiguousarray(ctrl._row_bound, dtype=float),
            np.array(ctrl._zdot_src, dtype=np.int64), np.array(ctrl._y_src, dtype=np.int64),
            ctrl.v.astype(float).copy(), f, i, lo.copy(), hi.copy(),
            np.zeros(len(ctrl._zdot_src)), np.zeros(n_chi), np.zeros(m), np.zeros((m, m)),
            np.zeros(rows), np.zeros(n_eta), np.zeros(rows))


@template
def step(fl_state, linearizing_law, fl_input, t, x, r, p, data, u_cmd, u_raw, v_out, stats):
    """Return 0 and write ``u``, ``v`` and the QP's counts for this sample (see the module)."""
    (Psi, K_eta, K_mpc, L0T, Rinv, G, PinvGt, H, row_input, row_sign, S, row_bound,
     zdot_src, y_src, v, f, i, u_min, u_max, z, chi, alpha, beta, h, last_x, last_lam) = data
    dt, tol = f[0], f[1]
    max_iter, constrained, coupled = i[0], i[1], i[2]
    m = v.shape[0]
    n_z = z.shape[0]
    fl_state(x, p, z)
    for j in range(n_z):
        s = zdot_src[j]
        chi[j] = z[s] if s < n_z else v[s - n_z]
    for k in range(y_src.shape[0]):
        s = y_src[k]
        chi[n_z + k] = (z[s] if s < n_z else v[s - n_z]) - r[k]
    stats[0], stats[1], stats[2], stats[3] = 0, 1, 0, 0
    i[3] = 0  # no QP to check
    if constrained == 0:
        vdot = -(K_mpc @ chi)
        for k in range(m):
            v[k] = v[k] + dt * vdot[k]
        fl_input(x, v, p, u_cmd)
    else:
        linearizing_law(x, p, alpha, beta)
        if coupled != 0:
            T = dt * (beta @ L0T)
            w = alpha + beta @ v
            Gc = S @ T
            hc = row_bound - S @ w
            for a in range(Gc.shape[0]):
                h[a] = hc[a]
                for b in range(Gc.shape[1]):
                    G[a, b] = Gc[a, b]
        else:
            for k in range(m):
                d = beta[k, k]
                if d == 0.0:
                    return 1
                lo = (u_min[k] - alpha[k]) / d
                hi = (u_max[k] - alpha[k]) / d
                if d < 0.0:
                    lo, hi = hi, lo
                # gamma_bar (Eq. 31), rows as M_bar's: per bounded input, upper then lower
                for a in range(row_input.shape[0]):
                    if row_input[a] == k:
                        h[a] = hi - v[k] if row_sign[a] > 0 else v[k] - lo
        q = Psi @ chi
        x_unc = -(K_eta @ chi)
        Kv = h - G @ x_unc
        feasible = True
        for a in range(Kv.shape[0]):
            if Kv[a] < 0.0:
                feasible = False
        if feasible:
            eta = x_unc.copy()
            stats[0] = 1
        else:
            if coupled != 0:  # the rows changed with the state: their dual matrices too
                Y = Rinv.T @ G.T
                PG = Rinv @ Y
                HH = Y.T @ Y
                for a in range(PG.shape[0]):
                    for b in range(PG.shape[1]):
                        PinvGt[a, b] = PG[a, b]
                for a in range(HH.shape[0]):
                    for b in range(HH.shape[1]):
                        H[a, b] = HH[a, b]
            eta, lam, it, ok = hildreth_solve(Rinv, G, PinvGt, H, q, h, x_unc, True,
                                              max_iter, tol)
            finite = True
            for a in range(eta.shape[0]):
                if not math.isfinite(eta[a]):
                    finite = False
            if not finite:  # the previous v kept: eta = 0
                eta = np.zeros(eta.shape[0])
                stats[0], stats[1], stats[2] = 0, 0, 1
            else:
                stats[0], stats[1] = it, 1 if ok else 0
                if ok:
                    i[3] = 1
                    for a in range(eta.shape[0]):
                        last_x[a] = eta[a]
                    for a in range(lam.shape[0]):
                        last_lam[a] = lam[a]
        vdot = L0T @ eta
        for k in range(m):
            v[k] = v[k] + dt * vdot[k]
        uu = alpha + beta @ v
        for k in range(m):
            u_cmd[k] = uu[k]
    for k in range(m):
        u_raw[k] = u_cmd[k]
        v_out[k] = v[k]
    return 0


@kernel
def check(data):
    """Whether the last step's QP (if it needed Hildreth's sweeps) missed its own tests."""
    Psi, G, h, last_x, last_lam, i, chi = data[0], data[5], data[23], data[24], data[25], \
        data[16], data[20]
    if i[3] == 0:
        return False
    return kkt_inaccurate(Psi @ chi, G, h, last_x, last_lam)


def controller_kernel(ctrl) -> ControllerKernel:
    """Return the compiled form of an :class:`~bench.controllers.mpc_fl.MpcFl` after ``reset``."""
    return ControllerKernel(step, data(ctrl), ("fl_state", "linearizing_law", "fl_input"),
                            holds_v=True, check=check, failures=FAILURES)
