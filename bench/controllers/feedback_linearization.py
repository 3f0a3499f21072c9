"""Input-state feedback linearization: the Brunovsky model and the v-bounds.

Under the linearizing law ``u = alpha(x) + beta(x) v`` (Eq. 6) the Brunovsky
state ``z`` obeys ``z' = A z + B v``, ``w = C z`` (Eq. 2) with one chain of
integrators per output. The input bounds ``u_min <= u <= u_max`` (Eq. 16) then
become bounds on the new input ``v`` that depend on the state (Eq. 17): the
*v-bounds* ``v_min(x) <= v <= v_max(x)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def brunovsky(relative_degrees: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the Brunovsky ``(A, B, C)`` of Eq. (6) for the given chain lengths.

    Parameters
    ----------
    relative_degrees
        Length ``r_i`` of the integrator chain of each output.

    Returns
    -------
    A : (n, n) array
        Block diagonal; each block a shift matrix of size ``r_i``.
    B : (n, m) array
        Column ``i`` is one at the last state of chain ``i``.
    C : (m, n) array
        Row ``i`` picks the first state of chain ``i``.
    """
    n, m = sum(relative_degrees), len(relative_degrees)
    A, B, C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    start = 0
    for i, r in enumerate(relative_degrees):
        for j in range(start, start + r - 1):
            A[j, j + 1] = 1.0  # the shift within chain i
        C[i, start] = 1.0
        B[start + r - 1, i] = 1.0
        start += r
    return A, B, C


def v_bounds(alpha: Sequence[float], beta, u_min: Sequence[float],
             u_max: Sequence[float]) -> tuple[list[float], list[float]]:
    """Return the v-bounds of Eq. (17) for a diagonal ``beta``.

    ``u_i = alpha_i + beta_ii v_i`` lies in ``[u_min_i, u_max_i]`` exactly when ``v_i``
    lies between ``(u_min_i - alpha_i)/beta_ii`` and ``(u_max_i - alpha_i)/beta_ii``;
    which of the two is the lower bound depends on the sign of ``beta_ii``.
    Written in plain floats: it runs at every sample.

    Parameters
    ----------
    alpha, beta
        The linearizing law at the current state, shapes ``(m,)`` and ``(m, m)``.
    u_min, u_max
        Input bounds, length ``m``; infinite entries give infinite v-bounds.

    Returns
    -------
    v_min, v_max : list of float

    Raises
    ------
    ValueError
        If ``beta`` is not diagonal (the bounds on ``v`` then are not a box) or has a
        zero on its diagonal (the law is singular).
    """
    m = len(alpha)
    v_min, v_max = [0.0] * m, [0.0] * m
    for i in range(m):
        row = beta[i]
        d = float(row[i])
        for j in range(m):
            if j != i and row[j] != 0.0:
                raise ValueError("beta is not diagonal: the v-bounds are coupled "
                                 "inequalities, not a box")
        if d == 0.0:
            raise ValueError("beta has a zero on its diagonal: the linearizing law is singular")
        lo = (u_min[i] - alpha[i]) / d
        hi = (u_max[i] - alpha[i]) / d
        v_min[i], v_max[i] = (hi, lo) if d < 0.0 else (lo, hi)
    return v_min, v_max
