"""The reachable target: the set point nearest the reference that the bounds can hold at rest.

The paper's Case B asks the joint to hold ``q1 = 0.6 rad``, which takes ``M g L sin 0.6 =
5.54 N m``, above every bound of the case: MPC-FL tracks a set point it can never hold and
swings over. With ``target = "reachable"`` a controller tracks instead the **steady-state
target** ``y_s``: of the outputs on the segment from where the run starts (its output at
rest, ``h(x0)``) to the reference ``r``, the one nearest ``r`` whose equilibrium input
(the plant's ``equilibrium(y)``, an equilibrium map) lies within the bounds shrunk by
``margin`` of their width on each side. This is the static part of MPC for tracking with
an artificial reference (Limon, Alvarado, Alamo and Camacho, Automatica 44, 2008), where
the target is the admissible steady state nearest the reference, and of a reference
governor's static form (the reference scaled back along the segment until it is
admissible). Along the segment, because the reference a run asks for is a set point and
the start is one the plant holds: the search is one-dimensional whatever the number of
outputs, and its answer is the reference itself wherever the bounds can hold it.

The margin keeps room to regulate: an equilibrium input on the bound leaves none for the
transients of the tracking error.
"""

from __future__ import annotations

import math

import numpy as np

#: The choices of a controller's ``target``: the paper's (the reference itself) and this one.
TARGETS = ("reference", "reachable")


def check_target(params) -> None:
    """Check a controller's ``target`` and ``target_margin`` (raise ``ValueError(key, ...)``)."""
    if params.target not in TARGETS:
        raise ValueError("target", " or ".join(repr(t) for t in TARGETS), params.target)
    m = params.target_margin
    if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0.0 <= m < 0.5:
        raise ValueError("target_margin", "a share of the bounds' width in [0, 0.5)", m)


def prepare(ctrl, plant) -> None:
    """Set a controller up to aim (its ``reset``): refuse a target the plant cannot give."""
    ctrl._aims = {}
    if ctrl.params.target == "reachable" and not callable(getattr(plant, "equilibrium", None)):
        raise ValueError("target", f"'reference' on plant {plant.name!r}, which has no "
                         "equilibrium map (equilibrium(y))", "reachable")


def aim(ctrl, r) -> np.ndarray:
    """Return what ``ctrl`` tracks for the reference ``r``: ``r``, or its reachable target.

    ``ctrl`` has ``params.target``, ``params.target_margin``, ``plant`` and ``bounds``, and
    was set up by :func:`prepare`; the target is found once per reference.
    """
    if ctrl.params.target == "reference":  # at every sample: nothing more
        return r
    r = np.asarray(r, float)
    key = r.tobytes()
    if key not in ctrl._aims:
        ctrl._aims[key] = reachable(ctrl.plant, r, ctrl.bounds, ctrl.params.target_margin)
    return ctrl._aims[key]


def aimed(ctrl, kernel, reference):
    """Return the controller kernel ``kernel`` handed the target of ``reference``."""
    if ctrl.params.target == "reference":
        return kernel
    import dataclasses

    return dataclasses.replace(kernel, reference=aim(ctrl, reference))


def admissible(u, bounds, margin: float) -> bool:
    """Whether the input ``u`` lies within ``bounds`` shrunk by ``margin`` of their width.

    A one-sided bound (the other infinite) is shrunk by ``margin * max(1, |bound|)``; an
    infinite side is not shrunk (no bound, nothing to keep free).
    """
    for ui, lo, hi in zip(np.ravel(u), bounds.u_min, bounds.u_max):
        both = math.isfinite(lo) and math.isfinite(hi)
        lo_s = lo + margin * (hi - lo if both else max(1.0, abs(lo))) if math.isfinite(lo) \
            else lo
        hi_s = hi - margin * (hi - lo if both else max(1.0, abs(hi))) if math.isfinite(hi) \
            else hi
        if not lo_s <= ui <= hi_s:
            return False
    return True


def reachable(plant, reference, bounds, margin: float, start=None,
              tol: float = 1e-10) -> np.ndarray:
    """Return the steady-state target ``y_s`` (see the module).

    ``start``: the output the segment starts from (default: ``plant.output`` at its
    ``initial_state()``). The segment is scanned at 200 points for the first that is not
    admissible, then bisected to ``tol`` (relative to its length) between the last that is
    and that one.

    Raises
    ------
    ValueError
        ``(key, expected, got)``: the start itself is not admissible (no segment to scan).
    """
    r = np.asarray(reference, float).ravel()
    y0 = np.asarray(plant.output(plant.initial_state()) if start is None else start,
                    float).ravel()

    def ok(lam: float) -> bool:
        try:
            _, u_e = plant.equilibrium(list(y0 + lam * (r - y0)))
        except ValueError:  # no equilibrium there
            return False
        return admissible(u_e, bounds, margin)

    if ok(1.0):
        return r
    if not ok(0.0):
        raise ValueError("target", f"a run that starts where the bounds shrunk by the margin "
                         f"({margin:g}) hold it at rest (y = {y0.tolist()})", "reachable")
    grid = np.linspace(0.0, 1.0, 201)
    good = 0.0
    for lam in grid[1:]:
        if not ok(float(lam)):
            bad = float(lam)
            break
        good = float(lam)
    while bad - good > tol:
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if ok(mid) else (good, mid)
    return y0 + good * (r - y0)
