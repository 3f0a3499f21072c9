"""SDRE's compiled step (Section 2.3): Newton-Kleinman from the previous sample's solution.

The same algorithm as :meth:`bench.controllers.sdre.Sdre.step` with
:func:`bench.controllers.sdre.newton_kleinman`: at each sample the plant's SDC
factorization ``(A(x), B(x))`` of the error dynamics about ``(x_ref, u_ref)``, the
Riccati equation of ``(A, B, Q, R)`` solved by Newton-Kleinman iteration started from the
previous sample's ``P`` (each Lyapunov equation through its Kronecker form), the same
stopping test and tolerances, and ``u = u_ref - R^-1 B^T P (x - x_ref)`` saturated to
the bounds.

The Kronecker system (16 x 16 for the paper's plants, at most 7 nonzeros a row) is
solved by :func:`lu_solve`, ``dgesv``'s elimination written out, not by
``np.linalg.solve`` (LAPACK's ``dgesv`` in numba), which allocates three arrays a call
and made the step two to three times slower (in a compiled loop over a run's states, 2
Newton steps a sample: 24 against 73 us on flexjoint_caseB, 38 against 68 us on
twolink_caseD, on a loaded 2-core machine). Its inputs agree with the Python step's
bit for bit on the joint and to 3e-13 relative on the arm.

``solve_continuous_are`` gives the first sample's ``P`` (solved when the run is set up,
at the plant's initial state) and the fallback when the iteration fails; the fallback is
scipy's, called from compiled code through ``numba.objmode`` (it never runs in the
paper's cases). ``data`` is :func:`make_data`'s tuple.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla
from numba import objmode

from bench.controllers.sdre import NK_MAX_ITER, NK_TOL, _lyapunov_map
from bench.kernels.base import kernel, template

#: The step's failure reasons (return code ``k`` is ``FAILURES[k - 1]``).
FAILURES = ("the reference differs from the one the compiled SDRE step was set up for",
            "solve_continuous_are failed")


def make_data(x_ref, u_ref, r, Q, R, Rinv, lo, hi, P_start, x_start) -> tuple:
    """Return the step's ``data``: constants, the state ``P`` and preallocated scratch.

    ``P_start`` is the Riccati solution at ``x_start``, the first sample's state (``None``
    if it could not be solved at set-up: the first sample then calls
    ``solve_continuous_are`` itself and fails as the Python step does).
    """
    n, m = Q.shape[0], R.shape[0]
    i1, i2 = _lyapunov_map(n)
    f = np.ascontiguousarray
    if P_start is None:
        P_start, x_start = np.zeros((n, n)), np.full(n, math.nan)
    return (f(x_ref, float), f(u_ref, float), f(r, float), f(Q, float), f(R, float),
            f(Rinv, float), np.array(lo, float), np.array(hi, float),
            np.zeros((n, n)),                            # P: the previous sample's solution
            f(P_start, float), f(x_start, float),
            np.zeros(1, np.int64),                       # samples done
            np.zeros((n, n)), np.zeros((n, m)),          # A, B
            np.zeros((m, n)), np.zeros((m, n)),          # B^T P, K
            np.zeros((n, n)), np.zeros(n * n + 1),       # A_k, [vec(A_k^T), 0]
            np.zeros(n * n), np.zeros((n * n, n * n)),   # rhs, the Kronecker form
            f(i1, np.int64), f(i2, np.int64),
            np.zeros(n * n),                             # vec(P_(k+1)) as solved
            np.zeros((n, n)), np.zeros((n, n)))          # P_(k+1), Cholesky scratch


def _care_into(A, B, Q, R, P) -> int:
    """Write ``solve_continuous_are(A, B, Q, R)`` into ``P``; return 0 if it raised."""
    try:
        P[:, :] = sla.solve_continuous_are(A, B, Q, R)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError):
        return 0
    return 1


@kernel
def care(A, B, Q, R, P):
    """``P = solve_continuous_are(A, B, Q, R)`` (scipy, from compiled code); 0 if it failed."""
    with objmode(ok="int64"):
        ok = _care_into(A, B, Q, R, P)
    return ok


@kernel
def copy_into(dst, src):
    """``dst[:, :] = src`` by loops (numba compiles an array slice assignment slowly)."""
    for i in range(dst.shape[0]):
        for j in range(dst.shape[1]):
            dst[i, j] = src[i, j]


@kernel
def positive_definite(P, W):
    """Whether the symmetric ``P`` is positive definite: upper Cholesky, as ``dpotrf``."""
    n = P.shape[0]
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= W[k, j] * W[k, j]
        if not s > 0.0:  # NaN too
            return False
        d = math.sqrt(s)
        W[j, j] = d
        for i in range(j + 1, n):
            s = P[j, i]
            for k in range(j):
                s -= W[k, j] * W[k, i]
            W[j, i] = s / d
    return True


@kernel
def lu_solve(L, b, x):
    """Solve ``L x = b`` by Gaussian elimination with partial pivoting, overwriting ``L``.

    ``dgesv``'s method (the first largest pivot, whole rows swapped), written out so that
    nothing is allocated and the zeros of the Kronecker form are skipped. Returns
    ``False`` if a pivot is zero (``L`` singular).
    """
    n = L.shape[0]
    for i in range(n):
        x[i] = b[i]
    for k in range(n):
        p, big = k, abs(L[k, k])
        for i in range(k + 1, n):
            if abs(L[i, k]) > big:
                p, big = i, abs(L[i, k])
        if big == 0.0:
            return False
        if p != k:
            for j in range(n):
                L[k, j], L[p, j] = L[p, j], L[k, j]
            x[k], x[p] = x[p], x[k]
        inv = 1.0 / L[k, k]
        for i in range(k + 1, n):
            f = L[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, n):
                    L[i, j] -= f * L[k, j]
                x[i] -= f * x[k]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= L[i, j] * x[j]
        x[i] = s / L[i, i]
    return True


@kernel
def gain(B, P, Rinv, BtP, K):
    """Write ``B^T P`` into ``BtP`` and the gain ``K = R^-1 B^T P`` into ``K``."""
    n, m = B.shape
    for i in range(m):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += B[k, i] * P[k, j]
            BtP[i, j] = s
    for i in range(m):
        for j in range(n):
            s = 0.0
            for k in range(m):
                s += Rinv[i, k] * BtP[k, j]
            K[i, j] = s


@kernel
def newton_kleinman(A, B, Q, Rinv, P, BtP, K, Ak, a, rhs, L, i1, i2, sol, Pn, W):
    """Solve the Riccati equation of ``(A, B, Q, R)`` by Newton-Kleinman from ``P``, in place.

    :func:`bench.controllers.sdre.newton_kleinman`: each step solves
    ``Ak^T P + P Ak = -(Q + Kk^T R Kk)`` with ``Kk = R^-1 B^T P_k``, ``Ak = A - B Kk``
    through its Kronecker form; it stops when the change (or, after the first step, its
    quadratic-convergence estimate ``d^2 / d_prev``) is below ``NK_TOL`` relative to
    ``max|P|``. Returns the iterations (``P`` then holds the solution) or 0 if it failed
    (the start was not stabilizing, or no convergence in ``NK_MAX_ITER``).
    """
    n, m = B.shape
    d_prev = -1.0
    for it in range(1, NK_MAX_ITER + 1):
        gain(B, P, Rinv, BtP, K)  # B^T P, then K = R^-1 B^T P
        for i in range(n):  # A_k = A - B K and rhs = -(Q + (B^T P)^T K)
            for j in range(n):
                s = 0.0
                for k in range(m):
                    s += B[i, k] * K[k, j]
                Ak[i, j] = A[i, j] - s
                s = 0.0
                for k in range(m):
                    s += BtP[k, i] * K[k, j]
                rhs[i * n + j] = -(Q[i, j] + s)
        for i in range(n):  # a = [vec(A_k^T), 0], row-major
            for j in range(n):
                a[i * n + j] = Ak[j, i]
        a[n * n] = 0.0
        nn = n * n
        for i in range(nn):  # kron(A_k^T, I) + kron(I, A_k^T), gathered
            for j in range(nn):
                L[i, j] = a[i1[i, j]] + a[i2[i, j]]
        if not lu_solve(L, rhs, sol):
            return 0
        for i in range(nn):
            if not math.isfinite(sol[i]):
                return 0
        for i in range(n):
            for j in range(n):
                Pn[i, j] = (sol[i * n + j] + sol[j * n + i]) / 2
        if not positive_definite(Pn, W):  # positive definite exactly when A_k was stable
            return 0
        d, big = 0.0, 0.0
        for i in range(n):
            for j in range(n):
                d = max(d, abs(Pn[i, j] - P[i, j]))
                big = max(big, abs(Pn[i, j]))
        scale = NK_TOL * max(1.0, big)
        copy_into(P, Pn)
        if d <= scale or (d_prev >= 0.0 and d < d_prev and d * d <= scale * d_prev):
            return it
        d_prev = d
    return 0


@template
def step(sdc_error, t, x, r, p, data, u_cmd, u_raw, v, stats):
    """One SDRE sample: ``u = sat(u_ref - R^-1 B(x)^T P(x) (x - x_ref))``.

    The plant's ``sdc_error`` gives ``(A(x), B(x))``; :func:`sample` does the rest (a
    kernel of its own: numba's disk cache does not keep a function that takes another as
    an argument, so this one is compiled in each process and is kept small).
    """
    r_ref = data[2]
    for i in range(r.shape[0]):
        if r[i] != r_ref[i]:
            return 1
    sdc_error(x, data[0], data[1], p, data[12], data[13])
    return sample(x, data, u_cmd, u_raw, v, stats)


@kernel
def sample(x, data, u_cmd, u_raw, v, stats):
    """Solve the Riccati equation at ``(A(x), B(x))`` (in ``data``); write the input."""
    (x_ref, u_ref, r_ref, Q, R, Rinv, lo, hi, P, P_start, x_start, done, A, B, BtP, K,
     Ak, a, rhs, L, i1, i2, sol, Pn, W) = data
    n, m = B.shape
    fell_back = 0
    if done[0] == 0:  # the first sample: CARE (solved at set-up if x is the initial state)
        same = True
        for i in range(n):
            same = same and x[i] == x_start[i]
        if same:
            copy_into(P, P_start)
        elif care(A, B, Q, R, P) == 0:
            return 2
    elif newton_kleinman(A, B, Q, Rinv, P, BtP, K, Ak, a, rhs, L, i1, i2, sol, Pn,
                           W) == 0:
        if care(A, B, Q, R, P) == 0:
            return 2
        fell_back = 1
    done[0] += 1
    gain(B, P, Rinv, BtP, K)
    for i in range(m):
        s = 0.0
        for j in range(n):
            s += K[i, j] * (x[j] - x_ref[j])
        u = u_ref[i] - s
        u_raw[i] = u
        if u < lo[i]:  # saturate: NaN passes, as np.minimum(np.maximum(u, lo), hi)
            u = lo[i]
        if u > hi[i]:
            u = hi[i]
        u_cmd[i] = u
        v[i] = math.nan
    stats[0] = 0
    stats[1] = 1
    stats[2] = 0
    stats[3] = fell_back
    return 0
