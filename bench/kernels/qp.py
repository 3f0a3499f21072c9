"""The QP accuracy test as a kernel: :func:`bench.qp.problem.kkt_residuals` compiled.

For a back end that forms ``x = -P^-1 (q + G' lam)`` (Hildreth) stationarity holds by
construction, so only primal feasibility, dual feasibility and the duality gap are
checked, with the same scaling and tolerances (:data:`~bench.qp.problem.KKT_TOL`,
:data:`~bench.qp.problem.GAP_TOL`).
"""

from __future__ import annotations

from bench.kernels.base import kernel
from bench.qp.problem import GAP_TOL, KKT_TOL


@kernel
def inaccurate(q, G, h, x, lam):
    """Whether ``(x, lam)`` misses the QP's own tests (:func:`~bench.qp.problem.is_inaccurate`)."""
    m = lam.shape[0]
    if m == 0:
        return False
    Gx = G @ x
    s_min, gx_inf, h_inf, lam_inf, lam_min = 0.0, 0.0, 0.0, 0.0, 0.0
    qx, lgx, hl, comp = 0.0, 0.0, 0.0, 0.0
    for a in range(m):
        s = h[a] - Gx[a]
        if a == 0 or s < s_min:
            s_min = s
        if a == 0 or lam[a] < lam_min:
            lam_min = lam[a]
        gx_inf = max(gx_inf, abs(Gx[a]))
        h_inf = max(h_inf, abs(h[a]))
        lam_inf = max(lam_inf, abs(lam[a]))
        lgx += lam[a] * Gx[a]
        hl += h[a] * lam[a]
        comp += abs(lam[a]) * abs(s)
    for b in range(x.shape[0]):
        qx += q[b] * x[b]
    primal = max(0.0, -s_min) / max(1.0, gx_inf, h_inf)
    dual = max(0.0, -lam_min) / max(1.0, lam_inf)
    gap = comp / max(1.0, abs(qx + lgx), abs(qx), abs(hl))
    return not (max(0.0, primal, dual) <= KKT_TOL and gap <= GAP_TOL)
