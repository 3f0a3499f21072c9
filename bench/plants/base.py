"""What a controller may know of a plant: small protocols, one a capability.

A plant is a nonlinear ODE ``x' = f(t, x, u)`` with output ``y = h(x)`` in the
shape of python-control's ``updfcn(t, x, u, params)``, its parameters living on
the plant object. ``dynamics`` and ``output`` take sequences of floats (a list,
a tuple or a 1-D array) and return tuples: the closed loop integrates them many
thousand times per run, and plain floats are several times faster than small
NumPy arrays.

A plant that supports input-state feedback linearization (Section 2.2 of Kuo &
Pongpanyaporn, 2022) also offers the transformation to Brunovsky coordinates
``z(x)`` (Eq. 5) and the linearizing law ``u = alpha(x) + beta(x) v`` (Eqs. 6-7),
under which ``z`` obeys a chain of integrators per output.

The other capabilities a controller may ask for are declared here too, so that a plugin's
author reads what to implement and the config check names what is missing
(:func:`needs`): :class:`SdcFactorizable` (SDRE), :class:`TakagiSugeno` (MPC-TSF) and
:class:`Symbolic` (NMPC). A controller lists what it asks in ``plant_needs``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

Vector = Sequence[float]


@runtime_checkable
class Plant(Protocol):
    """A nonlinear plant ``x' = f(t, x, u)``, ``y = h(x)``."""

    name: str
    n_x: int
    n_u: int
    n_y: int
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    # optional: each signal's unit ("rad", "N m"; "" for none), see :func:`units`
    # state_units, input_units, output_units: tuple[str, ...]

    def initial_state(self) -> tuple[float, ...]:
        """Return the initial state ``x(0)``."""

    def dynamics(self, t: float, x: Vector, u: Vector) -> tuple[float, ...]:
        """Return ``x' = f(t, x, u)``."""

    def output(self, x: Vector) -> tuple[float, ...]:
        """Return the output ``y = h(x)``."""

    def equilibrium(self, y_ref: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return the state and input ``(x_e, u_e)`` that hold ``y = y_ref`` at rest."""


@runtime_checkable
class FeedbackLinearizable(Plant, Protocol):
    """A plant with an input-state feedback linearization (Eqs. 4-7).

    ``relative_degrees[i]`` is the length of the integrator chain of output ``i``;
    they add up to ``n_x``. The Brunovsky state ``z`` stacks, per output, the
    output and its first ``r_i - 1`` derivatives, and ``v_i = y_i^(r_i)``.
    """

    relative_degrees: tuple[int, ...]

    def fl_state(self, x: Vector) -> tuple[float, ...]:
        """Return the Brunovsky coordinates ``z(x)`` (Eq. 5)."""

    def linearizing_law(self, x: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(alpha(x), beta(x))`` with ``u = alpha + beta v`` (Eqs. 6-7).

        ``alpha`` has shape ``(n_u,)`` and ``beta`` shape ``(n_u, n_u)``.
        """

    def fl_input(self, x: Vector, v: Vector) -> tuple[float, ...]:
        """Return ``u = alpha(x) + beta(x) v`` (Eq. 6), as fast scalar code."""


@runtime_checkable
class SdcFactorizable(Plant, Protocol):
    """A plant with a state-dependent coefficient form of its error dynamics (SDRE)."""

    def sdc_error(self, x: Vector, x_ref: Vector, u_ref: Vector
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(A(x), B)`` with ``x' = A(x) (x - x_ref) + B (u - u_ref)`` exactly.

        ``(x_ref, u_ref)`` is an equilibrium (:meth:`Plant.equilibrium`).
        """


@runtime_checkable
class TakagiSugeno(Plant, Protocol):
    """A plant with a Takagi-Sugeno fuzzy model (MPC-TSF)."""

    def ts_model(self, premise_range: float) -> object:
        """Return a :class:`bench.controllers.ts_fuzzy.TSModel` valid on the premise range."""


@runtime_checkable
class Symbolic(Plant, Protocol):
    """A plant whose ``f`` is also a CasADi expression (NMPC)."""

    def symbolic_dynamics(self, x, u):
        """Return ``x' = f(x, u)`` as a CasADi expression of CasADi ``x`` and ``u``."""


def needs(protocol: type) -> tuple[str, ...]:
    """Return the members ``protocol`` adds to :class:`Plant`, as ``plant_needs`` lists them.

    Attributes by name, methods with ``()`` (``("relative_degrees", "fl_state()", ...)``).
    """
    own = list(protocol.__dict__.get("__annotations__", {}))
    own += [k for k in protocol.__dict__ if not k.startswith("_") and k not in own]
    base = set(Plant.__dict__) | set(getattr(Plant, "__annotations__", {}))
    return tuple(f"{k}()" if callable(protocol.__dict__.get(k)) else k for k in own
                 if k not in base)


#: What every run asks of a plant (the config, :mod:`bench.simulate`, :mod:`bench.results`,
#: :mod:`bench.plots`): attributes, and methods written with ``()``. Each controller class adds
#: its own in ``plant_needs``; :func:`bench.experiments.check` looks for all of them.
RUN_NEEDS = ("name", "n_x", "n_u", "n_y", "state_names", "input_names", "output_names",
             "initial_state()", "dynamics()", "output()")
#: What a feedback-linearizing controller asks besides (:class:`FeedbackLinearizable`).
FL_NEEDS = needs(FeedbackLinearizable)


def units(plant, kind: str) -> tuple[str, ...]:
    """Return the units of a plant's ``kind`` signals (``"state"``, ``"input"``, ``"output"``).

    From the plant's own ``<kind>_units`` attribute, one string per signal (``"rad"``,
    ``"N m"``); a plant without it (a user's own) gets ``""``, no unit, for each.
    """
    names = getattr(plant, f"{kind}_names")
    got = getattr(plant, f"{kind}_units", ("",) * len(names))
    if (isinstance(got, str) or not isinstance(got, (tuple, list))
            or not all(isinstance(u, str) for u in got)):
        raise ValueError(f"{kind}_units: a tuple of strings, one per {kind} name "
                         f"({len(names)}), got {got!r}"[:200])
    if len(got) != len(names):
        raise ValueError(f"{kind}_units: one unit per {kind} name ({len(names)}), got "
                         f"{len(got)}")
    return tuple(got)


#: The signal kinds that have names and (optional) units.
SIGNAL_KINDS = ("state", "input", "output")


def label(name: str, unit: str) -> str:
    """Return an axis or column label: ``"q1 [rad]"``, or ``"q1"`` without a unit."""
    return f"{name} [{unit}]" if unit else name


def lacking(plant, needs) -> list[str]:
    """Return the members of ``needs`` (see :data:`RUN_NEEDS`) that ``plant`` lacks.

    A name ending in ``()`` must be a method (callable), any other an attribute.
    """
    def has(n):
        try:
            value = getattr(plant, n[:-2] if n.endswith("()") else n)
        except AttributeError:
            return False
        except Exception:  # noqa: BLE001 - there, but failing (a derivation): its use says why
            return True
        return callable(value) if n.endswith("()") else True

    return [n for n in needs if not has(n)]


def jacobians(plant: Plant, x: Vector, u: Vector, rel_step: float = 1e-6
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(A, B, C)``, the Jacobians of ``f`` and ``h`` at ``(x, u)``.

    A plant's own exact ones where it has them (``exact_jacobians(x, u)``: a symbolic
    plant's, :mod:`bench.symbolic`); else central differences with step
    ``rel_step * max(1, |x_i|)`` (and likewise for ``u``): exact for the linear parts, and
    for the smooth ``f`` of these plants accurate to about ``rel_step^2 |f'''|``, near 1e-10.
    """
    if callable(getattr(plant, "exact_jacobians", None)):
        return plant.exact_jacobians(x, u)
    x, u = np.asarray(x, float), np.asarray(u, float)

    def d(fun, at, i):
        h = rel_step * max(1.0, abs(at[i]))
        up, dn = at.copy(), at.copy()
        up[i] += h
        dn[i] -= h
        return (np.asarray(fun(up), float) - np.asarray(fun(dn), float)) / (2 * h)

    A = np.column_stack([d(lambda xx: plant.dynamics(0.0, xx, u), x, i)
                         for i in range(len(x))])
    B = np.column_stack([d(lambda uu: plant.dynamics(0.0, x, uu), u, i)
                         for i in range(len(u))])
    C = np.column_stack([d(plant.output, x, i) for i in range(len(x))])
    return A, B, C
