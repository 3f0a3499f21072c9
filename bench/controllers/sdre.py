"""SDRE: state-dependent Riccati equation control (Section 2.3; Section 4, item 3).

The plant supplies a state-dependent coefficient (SDC) factorization of its
*error* dynamics about the reference equilibrium ``(x_ref, u_ref)``::

    x' = A(x) (x - x_ref) + B(x) (u - u_ref)          (exact)

(for the joint: ``sin(q1) - sin(r) = [(sin(q1) - sin(r))/(q1 - r)] (q1 - r)``, see
:meth:`bench.plants.flexjoint.FlexJoint.sdc_error`). At every sample the
continuous algebraic Riccati equation of ``(A(x), B(x), Q, R)`` is solved and
``u = u_ref - R^-1 B^T P (x - x_ref)`` is saturated to the bounds. The
steady-state input ``u_ref`` is what holds the link against gravity at the
reference; a regulator on the plant's own factorization ``f(x) = A(x) x`` would
drive the state to zero instead.

The Riccati solve dominates the cost. It is done by Newton-Kleinman iteration
started from the previous sample's solution (one or two Lyapunov solves when
the state moved little), each Lyapunov equation solved through its Kronecker
form, with ``scipy.linalg.solve_continuous_are`` as the start and the fallback
when the iteration does not converge or its start is not stabilizing.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
from scipy.linalg.lapack import dgesv, dpotrf

from bench.controllers.base import (
    InputBounds,
    StepResult,
    check_weight,
    saturate,
    weight_matrix,
)
from bench.plants.base import SdcFactorizable, needs

NK_TOL = 1e-11
NK_MAX_ITER = 20


def newton_kleinman(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                    P0: np.ndarray, tol: float = NK_TOL, max_iter: int = NK_MAX_ITER,
                    Rinv: np.ndarray | None = None):
    """Solve ``A^T P + P A - P B R^-1 B^T P + Q = 0`` by Newton-Kleinman from ``P0``.

    Each step solves the Lyapunov equation ``Ak^T P + P Ak = -(Q + Kk^T R Kk)`` with
    ``Ak = A - B Kk``, ``Kk = R^-1 B^T P_k`` (so ``Kk^T R Kk = (B^T P_k)^T Kk``); ``Rinv``,
    if given, is ``R^-1``, computed once by a caller that solves many. The iteration
    converges quadratically, so the error of the newest iterate is about
    ``d_k^2 / d_(k-1)`` for successive changes ``d``; it stops when that estimate (or, at
    the first step, ``d`` itself) is below ``tol`` relative to ``max|P|``, which saves the
    confirming step that only shows a change at rounding level.

    Returns
    -------
    P : array or None
        The stabilizing solution, or ``None`` if the iteration failed (the start was not
        stabilizing, or it did not converge within ``max_iter``).
    iterations : int
    """
    n = A.shape[0]
    i1, i2 = _lyapunov_map(n)
    if Rinv is None:
        Rinv = np.linalg.inv(R)
    Bt = B.T
    P, d_prev = P0, None
    for it in range(1, max_iter + 1):
        BtP = Bt @ P
        K = Rinv @ BtP
        Ak = A - B @ K
        rhs = -(Q + BtP.T @ K)
        # Kronecker form of Ak^T P + P Ak on vec(P) (row-major): kron(Ak^T, I) + kron(I, Ak^T)
        a = np.append(Ak.T.ravel(), 0.0)
        L = a[i1] + a[i2]
        # LAPACK directly: numpy's wrappers cost more than the solve at this size
        _, _, sol, info = dgesv(L, rhs.reshape(-1), overwrite_a=1, overwrite_b=1)
        if info != 0 or not np.isfinite(sol).all():
            return None, it
        P_new = sol.reshape(n, n)
        P_new = (P_new + P_new.T) / 2
        if dpotrf(P_new)[1] != 0:  # positive definite exactly when the start was stabilizing
            return None, it
        d, scale = np.abs(P_new - P).max(), tol * max(1.0, np.abs(P_new).max())
        if d <= scale or (d_prev is not None and d < d_prev and d * d <= scale * d_prev):
            return P_new, it
        P, d_prev = P_new, d
    return None, max_iter


@functools.cache
def _lyapunov_map(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return index arrays that gather ``kron(M, I) + kron(I, M)`` (row-major) from ``M``.

    With ``a = [vec(M), 0]`` the Kronecker form is ``a[i1] + a[i2]``: each entry is an
    entry of ``M``, a sum of two diagonal ones, or zero (index ``n * n``), so the gather
    gives the same numbers as the two products.
    """
    zero = n * n
    r = np.arange(n)
    i, j, k, l = np.meshgrid(r, r, r, r, indexing="ij")  # entry [(i, j), (k, l)]  # noqa: E741
    i1 = np.where(j == l, i * n + k, zero)  # kron(M, I): M[i, k] delta_jl
    i2 = np.where(i == k, j * n + l, zero)  # kron(I, M): delta_ik M[j, l]
    return i1.reshape(n * n, n * n), i2.reshape(n * n, n * n)


@dataclass(frozen=True)
class SdreParams:
    """SDRE settings; defaults are the joint's Eq. (44).

    Attributes
    ----------
    Q : weight on the error state ``x - x_ref``
    R : weight on ``u - u_ref``
    riccati : ``"newton-kleinman"`` (warm-started, default) or ``"care"`` (a fresh
        ``solve_continuous_are`` at every sample)
    """

    Q: float | list[float] | list[list[float]] = 1.0
    R: float | list[float] | list[list[float]] = 1.0
    riccati: str = "newton-kleinman"

    def __post_init__(self):
        if self.riccati not in ("newton-kleinman", "care"):
            raise ValueError("riccati", "'newton-kleinman' or 'care'", self.riccati)
        check_weight(self.Q, "Q")
        check_weight(self.R, "R", positive=True)


@dataclass
class Sdre:
    """SDRE tracking control (Sections 2.3 and 4 of Kuo & Pongpanyaporn, 2022)."""

    params: SdreParams = field(default_factory=SdreParams)
    qp: str = "hildreth"  # unused: SDRE solves no QP
    qp_options: dict = field(default_factory=dict)
    name = "sdre"
    Params = SdreParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = False
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = needs(SdcFactorizable) + ("equilibrium()",)

    def reset(self, plant, dt: float, bounds: InputBounds) -> None:
        """Prepare the weights; the reference equilibrium is found at the first sample."""
        if not hasattr(plant, "sdc_error"):
            raise TypeError(f"plant {plant.name!r} has no SDC factorization for sdre")
        self.plant, self.bounds = plant, bounds
        self.Q = weight_matrix(self.params.Q, plant.n_x, "Q")
        self.R = weight_matrix(self.params.R, plant.n_u, "R")
        self.Rinv = np.linalg.inv(self.R)
        self.P = None
        self._ref = None

    def _riccati(self, A, B) -> tuple[np.ndarray, bool]:
        """Return the Riccati solution and whether Newton-Kleinman failed and CARE answered."""
        if self.P is not None and self.params.riccati == "newton-kleinman":
            P, _ = newton_kleinman(A, B, self.Q, self.R, self.P, Rinv=self.Rinv)
            if P is not None:
                return P, False
            return sla.solve_continuous_are(A, B, self.Q, self.R), True
        return sla.solve_continuous_are(A, B, self.Q, self.R), False

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Return the saturated SDRE input."""
        key = tuple(r.tolist())
        if self._ref is None or self._ref[0] != key:
            x_ref, u_ref = self.plant.equilibrium(r)
            self._ref = (key, x_ref, u_ref)
        _, x_ref, u_ref = self._ref
        A, B = self.plant.sdc_error(x, x_ref, u_ref)
        self.P, fell_back = self._riccati(A, B)
        K = self.Rinv @ (B.T @ self.P)
        u = u_ref - K @ (np.asarray(x, float) - x_ref)
        return StepResult(saturate(u, self.bounds), u_raw=u, fallback=fell_back)

    def kernel(self, plant, plant_kernel, dt: float, bounds: InputBounds, reference):
        """Return the compiled form of this run (:mod:`bench.kernels.sdre`).

        Sets the run up as :meth:`reset` and the first :meth:`step` do: the reference
        equilibrium, ``R^-1``, and the first sample's ``P`` by ``solve_continuous_are`` at
        the plant's initial state.
        """
        from bench.kernels import sdre as ks
        from bench.kernels.base import ControllerKernel, NoCompiledForm

        if self.params.riccati != "newton-kleinman":
            raise NoCompiledForm(f"sdre with riccati = {self.params.riccati!r} (only "
                                 "'newton-kleinman' has a compiled form)")
        plant_kernel.function("sdc_error")  # NoCompiledForm if the plant has none
        self.reset(plant, dt, bounds)
        r = np.asarray(reference, float).reshape(plant.n_y)
        x_ref, u_ref = plant.equilibrium(r)
        x0 = np.array(plant.initial_state(), float)
        A, B = plant.sdc_error(x0, x_ref, u_ref)
        try:
            P0 = sla.solve_continuous_are(A, B, self.Q, self.R)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError):
            P0 = None  # the first sample tries again, and fails as step does
        lo, hi = bounds.arrays
        data = ks.make_data(x_ref, u_ref, r, self.Q, self.R, self.Rinv, lo, hi, P0, x0)
        return ControllerKernel(step=ks.step, data=data, plant_functions=("sdc_error",),
                                holds_v=False, check=None, failures=ks.FAILURES)
