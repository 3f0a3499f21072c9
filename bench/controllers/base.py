"""The controller interface shared by every controller, and input bounds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from bench.plants.base import Plant


@dataclass(frozen=True)
class InputBounds:
    """Input constraints ``u_min <= u <= u_max`` (Eq. 16); infinite entries are absent.

    Attributes
    ----------
    u_min, u_max : tuple of float
        One entry per input [the input's unit, N m for the paper's plants].
    """

    u_min: tuple[float, ...]
    u_max: tuple[float, ...]

    @classmethod
    def none(cls, n_u: int) -> InputBounds:
        """Return the absence of bounds for ``n_u`` inputs."""
        return cls((-math.inf,) * n_u, (math.inf,) * n_u)

    @property
    def active(self) -> bool:
        """Whether any bound is finite."""
        return any(math.isfinite(v) for v in self.u_min + self.u_max)

    @property
    def label(self) -> str:
        """Label used in CSV files and legends: ``none``, ``±4.5``, ``[-1, 2]`` or per input."""
        if not self.active:
            return "none"
        parts = []
        for lo, hi in zip(self.u_min, self.u_max):
            parts.append(f"±{_g(hi)}" if lo == -hi else f"[{_g(lo)}, {_g(hi)}]")
        if len(set(parts)) == 1:  # the same bound on every input: say it once
            return parts[0]
        return "/".join(parts)

    @property
    def slug(self) -> str:
        """File-name-safe form of :attr:`label`."""
        return (self.label.replace("±", "pm").replace("/", "_").replace("[", "")
                .replace("]", "").replace(", ", "to").replace("inf", "inf"))

    def clip(self, u: Sequence[float]) -> tuple[float, ...]:
        """Return ``u`` clipped to the bounds."""
        return tuple([min(max(ui, lo), hi) for ui, lo, hi in zip(u, self.u_min, self.u_max)])

    @cached_property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u_min, u_max)`` as read-only arrays, made once."""
        lo, hi = np.array(self.u_min, float), np.array(self.u_max, float)
        lo.flags.writeable = hi.flags.writeable = False
        return lo, hi


def saturate(u, bounds: InputBounds) -> np.ndarray:
    """Return ``u`` clipped to the bounds: the saturation applied by LQT-FL, MPC-TSF and SDRE.

    The paper (Section 4) applies "a saturation function ... to the three compared
    control schemes in order to satisfy the input constraints"; this is that function,
    shared by all three.
    """
    lo, hi = bounds.arrays
    return np.minimum(np.maximum(np.asarray(u, float), lo), hi)


def _g(v: float) -> str:
    """Return a bound as ``:g`` writes it (``4.5``, ``1e+06``) where that gives it back.

    ``:g`` kept six digits, so ``1.000001`` and ``1.000002`` were both ``±1`` and the
    second was refused as a repeat; the label names files and enters the run key.
    """
    short = f"{v:g}"
    if float(short) == v:  # six digits say it (every label before: the same run keys)
        return short
    return repr(float(v))


@dataclass
class StepResult:
    """What a controller returns at a sample.

    Attributes
    ----------
    u : (n_u,) array
        Input to apply, within the bounds for the constrained controllers.
    v : (n_u,) array or None
        The new input ``v`` of a feedback-linearizing controller, so that the loop
        can realise ``u = alpha(x) + beta(x) v`` between samples; ``None`` otherwise.
    qp_iterations : int
        Iterations of the QP solved at this sample (0 if none).
    qp_converged : bool
        Whether that QP met its back end's stopping test.
    u_raw : (n_u,) array or None
        The controller's own input before the shared saturation, when it applies one
        (``None``: the same as ``u``). It shows whether the bounds were met by design.
    qp_failed : bool
        Whether the QP back end failed at this sample (raised, or returned no finite
        solution), so that the controller fell back on its previous input.
    fallback : bool
        Whether the controller's own method failed at this sample and a slower one gave
        the answer (SDRE: Newton-Kleinman, then ``solve_continuous_are``).
    qp_inaccurate : bool or callable
        Whether that QP's solution missed the QP's own optimality or feasibility test
        (:attr:`bench.qp.QPResult.inaccurate`) although it was used; or a callable that
        says so (:func:`later`), which the sampled loop calls after it has timed the step:
        the check is a measurement, not part of the controller's work.
    """

    u: np.ndarray
    v: np.ndarray | None = None
    qp_iterations: int = 0
    qp_converged: bool = True
    u_raw: np.ndarray | None = None
    qp_failed: bool = False
    fallback: bool = False
    qp_inaccurate: object = False

    def inaccurate(self) -> bool:
        """Return :attr:`qp_inaccurate`, working it out if it was left for later."""
        bad = self.qp_inaccurate
        return bool(bad()) if callable(bad) else bool(bad)


def later(res) -> object:
    """Return what :attr:`StepResult.qp_inaccurate` takes for a QP result ``res``.

    Its check, to be done once the step's time is taken (``False``: nothing to check).
    """
    return (lambda: res.inaccurate) if getattr(res, "check", None) is not None else False


class Controller(Protocol):
    """A sampled controller: set up once per run by ``reset``, called at each sample.

    What a plugin's controller implements (README "Add a controller"). bench builds it as
    ``cls(params=Params(...), qp=..., qp_options=...)``, ``Params`` its parameter dataclass,
    whose fields are the ``[[controller]]`` table's keys (types checked; a
    ``ValueError(key, expected, got)`` from its ``__post_init__`` is a one-line config
    error). ``plant_needs`` lists what it asks of a plant (:func:`bench.plants.base.needs`
    of a capability protocol; the check names what a plant lacks). ``name`` is its label
    in files and figures unless the config gives ``label``.

    Optional members: ``hold_law()``, for a controller that returns a new input ``v``: the
    law ``u = law(x, v)`` that realises a held ``v`` between samples (``fl_hold = "v"``; the
    feedback-linearizing controllers hand the plant's ``fl_input``); without it the loop
    holds ``u``. ``kernel(plant, plant_kernel, dt, bounds, reference)``: the compiled form
    (:mod:`bench.kernels.base`), for the compiled engine.
    """

    name: str
    Params: type
    plant_needs: tuple[str, ...]

    def reset(self, plant: Plant, dt: float, bounds: InputBounds) -> None:
        """Prepare a run on ``plant`` at control interval ``dt`` [s] within ``bounds``."""

    def step(self, t: float, x: np.ndarray, r: np.ndarray) -> StepResult:
        """Return the input at time ``t`` for state ``x`` and reference ``r``."""


def weight_matrix(w: float | Sequence[float] | Sequence[Sequence[float]], n: int,
                  what: str) -> np.ndarray:
    """Return an ``n x n`` weight from a scalar (times identity), a diagonal or a full matrix."""
    a = np.asarray(w, dtype=float)
    if a.ndim == 0:
        M = float(a) * np.eye(n)
    elif a.shape == (n,):
        M = np.diag(a)
    elif a.shape == (n, n):
        M = a
    else:
        M = None
    if M is not None:
        if a.ndim < 2 and np.isfinite(a).all():  # a multiple of the identity, or a
            if not (a >= 0).all():  # diagonal: PSD when no entry is negative
                raise ValueError(what, "a symmetric positive semidefinite weight", w)
            return M
        if not np.allclose(M, M.T) or np.linalg.eigvalsh((M + M.T) / 2).min() < 0:
            raise ValueError(what, "a symmetric positive semidefinite weight", w)
        return M
    raise ValueError(what, f"a scalar, {n} diagonal entries or an {n}x{n} matrix "
                     f"(the size of this controller's state)", w)


def check_weight(w, what: str, positive: bool = False) -> None:
    """Raise ``ValueError(key, expected, got)`` if a scalar or diagonal weight is negative.

    With ``positive``, zero is rejected too (an input weight must be positive definite).
    Full matrices are checked when the controller knows their size (:func:`weight_matrix`).
    """
    a = np.asarray(w, dtype=float)
    if a.ndim <= 1 and (a.min() <= 0 if positive else a.min() < 0):
        raise ValueError(what, "a positive weight" if positive else "a non-negative weight", w)
