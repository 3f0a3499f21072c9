"""Hildreth's procedure compiled with numba: the whole solve in one machine-code call.

Optional: :mod:`bench.qp.hildreth` uses it when numba is installed (the ``fast`` and
``test`` extras) and ``impl`` is ``"auto"`` or ``"numba"``. The arithmetic is that of
:func:`bench.qp.hildreth.hildreth_dual`, in the same order, so that both give the same
iterates; ``tests/test_hildreth.py`` checks that they agree.
"""

from __future__ import annotations

import numpy as np

from bench.kernels.base import kernel


@kernel
def solve(Rinv, G, PinvGt, H, q, h, x_unc, has_unc, max_iter, tol):  # pragma: no cover
    """Return ``(x, lam, iterations, converged)`` for ``min 1/2 x'Px + q'x``, ``Gx <= h``.

    ``Rinv`` is the inverse of the upper-triangular factor of ``P``; ``PinvGt = P^-1 G^T``
    and ``H = G P^-1 G^T``. With ``has_unc`` the unconstrained minimiser is ``x_unc``.
    The arrays are new; :func:`solve_into` writes into the caller's.
    """
    x, lam, K = np.empty(Rinv.shape[0]), np.empty(G.shape[0]), np.empty(G.shape[0])
    it, ok = solve_into(Rinv, G, PinvGt, H, q, h, x_unc, has_unc, max_iter, tol, x, lam, K)
    return x, lam, it, ok


@kernel
def solve_into(Rinv, G, PinvGt, H, q, h, x_unc, has_unc, max_iter, tol, x, lam, K
               ):  # pragma: no cover
    """Solve as :func:`solve` into ``x`` and ``lam`` (``K``: scratch, one entry per row).

    Returns ``(iterations, converged)``. Allocates nothing: the compiled loop calls it at
    every sample whose unconstrained optimum misses a row.
    """
    n = Rinv.shape[0]
    m = G.shape[0]
    if has_unc:
        for k in range(n):
            x[k] = x_unc[k]
    else:
        for k in range(n):  # x = -Rinv (Rinv^T q)
            s = 0.0
            for j in range(k, n):
                y = 0.0
                for i in range(j + 1):
                    y += Rinv[i, j] * q[i]
                s += Rinv[k, j] * y
            x[k] = -s
    for i in range(m):
        lam[i] = 0.0
    if m == 0:
        return 0, True
    feasible = True
    for i in range(m):
        s = 0.0
        for k in range(n):
            s += G[i, k] * x[k]
        K[i] = h[i] - s
        if K[i] < 0.0:
            feasible = False
    if feasible:
        return 1, True
    it_used, ok = max_iter, False
    for it in range(1, max_iter + 1):
        change, scale = 0.0, 1.0
        for i in range(m):
            hii = H[i, i]
            old = lam[i]
            if hii <= 0.0:
                new = 0.0
            else:
                w = K[i] - hii * old
                for j in range(m):
                    w += H[i, j] * lam[j]
                new = -w / hii
                if new < 0.0:
                    new = 0.0
            lam[i] = new
            d = abs(new - old)
            if d > change:
                change = d
            if new > scale:
                scale = new
        if change <= tol * scale:
            it_used, ok = it, True
            break
    for k in range(n):
        s = 0.0
        for i in range(m):
            s += PinvGt[k, i] * lam[i]
        x[k] -= s
    return it_used, ok
