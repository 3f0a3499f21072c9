"""Takagi-Sugeno fuzzy models (Section 2.4, Eqs. 13-15).

Rule ``i``: *if* the premise variables are ``M_i`` *then* ``x' = A_i x + B_i u``,
``y = C_i x``. The model is inferred by blending the rules with the normalised
firing strengths ``h_i(xi)`` (Eq. 15), which sum to one:
``A = sum_i h_i A_i`` (Eq. 14), likewise ``B`` and ``C``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TSModel:
    """A Takagi-Sugeno fuzzy model.

    Attributes
    ----------
    A, B, C
        The rules' matrices, one of each per rule.
    memberships
        ``h(x)``: the normalised firing strengths of the rules at state ``x`` (Eq. 15).
    description
        Premise variables, rules and membership functions, in words.
    """

    A: Sequence[np.ndarray]
    B: Sequence[np.ndarray]
    C: Sequence[np.ndarray]
    memberships: Callable[[Sequence[float]], np.ndarray]
    description: str = ""

    def __post_init__(self):
        # The rules flattened side by side once, so that a blend is one product h @ W.
        mats = [np.hstack([np.asarray(a, float).ravel(), np.asarray(b, float).ravel(),
                           np.asarray(c, float).ravel()]) for a, b, c in zip(self.A, self.B,
                                                                             self.C)]
        shapes = (np.shape(self.A[0]), np.shape(self.B[0]), np.shape(self.C[0]))
        object.__setattr__(self, "_W", np.array(mats))
        object.__setattr__(self, "_shapes", shapes)

    def blend(self, x: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the blended ``(A, B, C)`` at state ``x`` (Eq. 14)."""
        flat = np.asarray(self.memberships(x), float) @ self._W
        (sa, sb, sc) = self._shapes
        na, nb = sa[0] * sa[1], sb[0] * sb[1]
        return (flat[:na].reshape(sa), flat[na:na + nb].reshape(sb),
                flat[na + nb:].reshape(sc))
