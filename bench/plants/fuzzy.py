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

    def blend(self, x: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the blended ``(A, B, C)`` at state ``x`` (Eq. 14)."""
        h = self.memberships(x)
        A = sum(hi * Ai for hi, Ai in zip(h, self.A))
        B = sum(hi * Bi for hi, Bi in zip(h, self.B))
        C = sum(hi * Ci for hi, Ci in zip(h, self.C))
        return A, B, C
