"""Input bounds along the horizon: MPC-FL's v-bounds imposed at several predicted points.

The paper's MPC-FL keeps only the first sample's input within the bounds (Eqs. 28-31).
On a plant that the bounds cannot hold where the reference asks (Case B), the optimum
then plans inputs beyond the bounds a little later, which the next samples cannot give:
the controller learns of the bound only when it reaches it. With ``constraint_points = P``
(``P > 1``) the bounds are imposed at ``P - 1`` more points ``tau_j = j s`` of the
prediction, ``s = constraint_spacing``.

**The prediction** (exact, for the feedback-linearized model). With ``xi(tau) =
expm(A_l^T tau) eta`` (so ``v' = L(0)^T xi``) the Brunovsky state ``z``, the input ``v``
and ``xi`` obey one linear ODE, ``X' = M X`` with ``X = [z; v; xi]``::

    M = [[A, B, 0], [0, 0, L(0)^T], [0, 0, A_l^T]],
    X(0) = [z(t_i); v(t_i - dt); 0] + [0; dt L(0)^T; I] eta,

``v(t_i) = v(t_i - dt) + dt L(0)^T eta`` being the input the controller applies. So
``z(tau_j) = Z_j w + E_j eta`` and ``v(tau_j) = V_j w + F_j eta`` with ``w = [z(t_i);
v(t_i - dt)]``, the matrices ``expm(M tau_j)`` computed once per run.

**The bounds there** are ``u_min <= u(z_j, v_j) <= u_max`` with ``u(z, v) = alpha(x) +
beta(x) v`` and ``x`` the state of ``z`` (the plant's ``fl_state_inverse``): nonlinear in
``eta`` through ``z_j``. They are **linearized to first order** about the prediction of the
previous sample's optimum ``eta_bar`` (``eta = 0``, the input held, at the first sample and
after a failed solve), as a real-time iteration does: ``u(z_j, v_j) ~ u_bar_j + D_j (z_j -
z_bar_j) + beta_bar_j (v_j - v_bar_j)``, ``D_j = du/dz`` the plant's ``fl_input_jacobian``
(else forward differences, :func:`input_jacobian`), so with ``T_j = D_j E_j + beta_bar_j
F_j`` the rows are ``S T_j eta <= b - S (u_bar_j - T_j eta_bar)`` (``S`` picks one input's
finite bound, signed, per row, as in :meth:`~bench.controllers.mpc_fl.MpcFl.coupled_rows`;
the compiled kernel picks the row by index).
What stays exact: the first point's rows (the paper's, at the measured state), the
predicted ``z`` and ``v`` for a given ``eta``, and each point's input at ``eta = eta_bar``;
the error is second order in ``eta - eta_bar``. (Freezing ``alpha`` and ``beta`` at the
predicted state instead, the zeroth-order form, made the rows contradict on Case B: the
joint's ``alpha`` holds the stiff ``K (q1 - q2)``, which moves with ``z_3 = q1''``.)

The predicted points' rows can contradict each other or the first point's (the state
already carries the plant past where the bounds can stop it, or the plan aims at a set
point no input within the bounds holds): when the QP with them is not solved (Hildreth
stops at its cap, or a back end fails) the step is solved again with the first sample's
rows alone (:meth:`~bench.controllers.mpc_fl.MpcFl.step`), and the sample counts as a
``fallback`` of the run. The points lie within the prediction horizon: ``(P - 1) s <= Tp``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

#: Most points: beyond some tens the rows only repeat one another.
MAX_POINTS = 50


def check_points(params) -> None:
    """Check ``constraint_points`` and ``constraint_spacing`` (raise ``ValueError(key, ...)``)."""
    n = params.constraint_points
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_POINTS:
        raise ValueError("constraint_points", f"a number of points from 1 (the paper's: the "
                         f"first sample) to {MAX_POINTS}", n)
    s = params.constraint_spacing
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not (
            s > 0 and math.isfinite(s)):
        raise ValueError("constraint_spacing", "a positive time between the points [s]", s)
    if (n - 1) * s > params.Tp:
        raise ValueError("constraint_spacing", f"points within the prediction horizon: "
                         f"(constraint_points - 1) x constraint_spacing at most Tp = "
                         f"{params.Tp:g} s", s)


def points(ctrl) -> int:
    """Return how many points the bounds are imposed at (1: the first sample only)."""
    return ctrl.params.constraint_points


def prepare(ctrl, plant, A: np.ndarray, B: np.ndarray) -> None:
    """Build the prediction of ``z`` and ``v`` at the points (``ctrl`` after its Laguerre MPC).

    Sets ``ctrl._horizon`` to ``None`` (one point) or ``(Z, E, V, F)``: arrays of shape
    ``(P - 1, n_z, n_z + m)``, ``(P - 1, n_z, n_eta)``, ``(P - 1, m, n_z + m)`` and
    ``(P - 1, m, n_eta)``; and ``ctrl._eta`` (the previous optimum) to zeros.
    """
    ctrl._horizon = None
    ctrl._eta = np.zeros(ctrl.mpc.build.n_eta)
    P = points(ctrl)
    if P == 1:
        return
    if not callable(getattr(plant, "fl_state_inverse", None)):
        raise ValueError("constraint_points", f"1 on plant {plant.name!r}, which has no "
                         f"inverse of its Brunovsky coordinates (fl_state_inverse(z))", P)
    Al, L0 = ctrl.mpc.build.Al, ctrl.mpc.build.L0
    n_z, m, n_eta = A.shape[0], B.shape[1], Al.shape[0]
    n = n_z + m + n_eta
    M = np.zeros((n, n))
    M[:n_z, :n_z], M[:n_z, n_z:n_z + m] = A, B
    M[n_z:n_z + m, n_z + m:] = L0.T
    M[n_z + m:, n_z + m:] = Al.T
    D = np.zeros((n, n_eta))
    D[n_z:n_z + m] = ctrl.dt * L0.T
    D[n_z + m:] = np.eye(n_eta)
    s = float(ctrl.params.constraint_spacing)
    Phis = [sla.expm(M * (j * s)) for j in range(1, P)]
    if not all(np.isfinite(Ph).all() for Ph in Phis):  # cannot be, within the horizon
        raise ValueError("constraint_spacing", "points whose prediction is finite", s)
    # X(0) = [w; 0] + D eta: the columns of w are the first n_z + m of expm(M tau)
    Z = np.array([Ph[:n_z, :n_z + m] for Ph in Phis])
    E = np.array([Ph[:n_z] @ D for Ph in Phis])
    V = np.array([Ph[n_z:n_z + m, :n_z + m] for Ph in Phis])
    F = np.array([Ph[n_z:n_z + m] @ D for Ph in Phis])
    ctrl._horizon = tuple(np.ascontiguousarray(a) for a in (Z, E, V, F))


def rows(ctrl, z0, G0: np.ndarray, h0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the QP's rows ``G eta <= h``: the first sample's ``(G0, h0)``, then each point's.

    ``z0`` is the present Brunovsky state. Each point's input ``u(z, v) = alpha(x(z)) +
    beta(x(z)) v`` is linearized about the prediction of ``ctrl._eta`` (the previous optimum):
    ``u ~ u_bar + D (z - z_bar) + beta_bar (v - v_bar)`` (:func:`input_jacobian`).
    """
    Z, E, V, F = ctrl._horizon
    plant, S, b = ctrl.plant, ctrl._row_select, ctrl._row_bound
    w = np.concatenate((np.asarray(z0, float), ctrl.v))
    eta = ctrl._eta
    Gs, hs = [G0], [h0]
    for j in range(Z.shape[0]):
        z_bar, v_bar = Z[j] @ w + E[j] @ eta, V[j] @ w + F[j] @ eta
        u_bar, D, beta = input_jacobian(plant, z_bar, v_bar)
        T = D @ E[j] + beta @ F[j]  # d u / d eta
        Gs.append(S @ T)  # S picks one input, signed, per row
        hs.append(b - S @ (u_bar - T @ eta))
    return np.vstack(Gs), np.concatenate(hs)


#: Relative step of the forward differences of :func:`input_jacobian`: near the square root
#: of the rounding error, where a forward difference is most accurate (about 1e-8 relative).
STEP = 1.5e-8


def input_jacobian(plant, z, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``u(z, v)``, ``d u / d z`` and ``beta(x(z))``.

    ``u(z, v) = alpha(x) + beta(x) v`` with ``x = plant.fl_state_inverse(z)``. ``du/dz`` is
    the plant's ``fl_input_jacobian(z, v)`` where it has one (the built-in plants: exact, and
    what the compiled engine takes), else forward differences.
    """
    z = np.asarray(z, float)
    v = list(map(float, v))

    def u_of(zz):
        return np.array(plant.fl_input(plant.fl_state_inverse(zz.tolist()), v), float)

    alpha, beta = (np.asarray(a, float) for a in
                   plant.linearizing_law(plant.fl_state_inverse(z.tolist())))
    if callable(getattr(plant, "fl_input_jacobian", None)):  # the plant's own, exact
        return alpha + beta @ np.array(v), np.asarray(plant.fl_input_jacobian(z.tolist(), v),
                                                      float), beta
    u = u_of(z)  # the differences' base, as they take it
    D = np.empty((len(v), len(z)))
    for k in range(len(z)):
        h = STEP * max(1.0, abs(z[k]))
        zp = z.copy()
        zp[k] += h
        D[:, k] = (u_of(zp) - u) / h
    return u, D, beta
