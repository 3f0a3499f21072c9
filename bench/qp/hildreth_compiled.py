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
    """
    n = Rinv.shape[0]
    m = G.shape[0]
    if has_unc:
        x0 = x_unc.copy()
    else:
        y = Rinv.T @ q
        x0 = -(Rinv @ y)
    lam = np.zeros(m)
    if m == 0:
        return x0, lam, 0, True
    K = h - G @ x0
    feasible = True
    for i in range(m):
        if K[i] < 0.0:
            feasible = False
            break
    if feasible:
        return x0, lam, 1, True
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
    x = x0.copy()
    for k in range(n):
        s = 0.0
        for i in range(m):
            s += PinvGt[k, i] * lam[i]
        x[k] -= s
    return x, lam, it_used, ok
