"""Tracking metrics, as pure functions of sampled arrays.

Definitions (the paper gives none; these are the usual ones, stated so that
numbers can be compared):

rise time
    time from the first crossing of ``y0 + 0.1 (r - y0)`` to the first crossing
    of ``y0 + 0.9 (r - y0)``, each crossing interpolated linearly between
    samples [s]. ``y0`` is the output at ``t = 0``.
settling time
    the time after which ``|y - r|`` stays within ``band |r - y0|`` (2 %
    by default) until the end of the run, the last exit from the band
    interpolated between samples [s].
maximum overshoot
    ``max(0, max_t s (y - r))`` with ``s = sign(r - y0)``, in the output's own
    unit (rad), as in the paper's tables; ``control.step_info`` reports percent.
RMSE
    ``sqrt(mean((y - r)^2))`` over all samples of the run, ``t = 0`` included.
    It depends on the run's length, which the paper does not state.

A metric that does not exist (the output never reaches 90 %, never settles)
is NaN, with a reason; it is never 0 and never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Measured:
    """A metric value, or NaN with the reason it does not exist."""

    value: float
    reason: str = ""


def _crossing(t: np.ndarray, y: np.ndarray, level: float, sign: float) -> float:
    """Return the first time ``sign * (y - level) >= 0``, interpolated; NaN if never."""
    above = sign * (y - level) >= 0
    if not above.any():
        return math.nan
    k = int(np.argmax(above))
    if k == 0:
        return float(t[0])
    y0, y1 = y[k - 1], y[k]
    frac = (level - y0) / (y1 - y0)
    return float(t[k - 1] + frac * (t[k] - t[k - 1]))


def rise_time(t: np.ndarray, y: np.ndarray, r: float, limits=(0.1, 0.9)) -> Measured:
    """Return the rise time between the ``limits`` fractions of the step ``y0 -> r`` [s]."""
    y0 = float(y[0])
    step = r - y0
    if step == 0:
        return Measured(math.nan, "no step: the output starts at the reference")
    s = math.copysign(1.0, step)
    t_lo = _crossing(t, y, y0 + limits[0] * step, s)
    t_hi = _crossing(t, y, y0 + limits[1] * step, s)
    if math.isnan(t_hi):
        return Measured(math.nan, f"never reached {limits[1]:.0%} of the reference")
    return Measured(t_hi - t_lo)


def settling_time(t: np.ndarray, y: np.ndarray, r: float, band: float = 0.02) -> Measured:
    """Return the time after which ``|y - r| <= band |r - y0|`` for good [s].

    With no step (``y0 = r``) the band is ``band * max(|r|, 1)`` in the output's unit, so that
    an output that starts at its reference and leaves it does not read as settled.
    """
    y0 = float(y[0])
    tol = band * abs(r - y0)
    if tol == 0:  # no step: it must still stay about the reference, within band * max(|r|, 1)
        tol = band * max(abs(r), 1.0)
    err = np.abs(y - r)
    outside = err > tol
    if not outside.any():
        return Measured(float(t[0]))
    k = int(np.nonzero(outside)[0][-1])
    if k == len(y) - 1:
        return Measured(math.nan, f"not within the {band:.0%} band at the end of the run")
    e0, e1 = err[k], err[k + 1]
    frac = (e0 - tol) / (e0 - e1)
    return Measured(float(t[k] + frac * (t[k + 1] - t[k])))


def overshoot(y: np.ndarray, r: float) -> float:
    """Return the maximum overshoot beyond ``r`` in the output's unit (0 if none)."""
    s = math.copysign(1.0, r - float(y[0])) if r != y[0] else 1.0
    return float(max(0.0, np.max(s * (y - r))))


def rmse(y: np.ndarray, r: float) -> float:
    """Return the root-mean-square tracking error over all samples."""
    return float(np.sqrt(np.mean((y - r) ** 2)))


#: A settling time in this last share of the run says the output entered the band, not that
#: it stays there: a link swinging through the reference at the last samples would
#: otherwise read as settled (its status is then ``not tracking``, the time is kept).
SETTLED_TAIL = 0.05


def settled_late(t: np.ndarray, settled_at: float, band: float = 0.02) -> str:
    """Return why a settling time says too little (empty if it does not).

    The output is within the band from ``settled_at`` to the end of the run; if that is only
    the last :data:`SETTLED_TAIL` of the run, nothing says it stays there.
    """
    if math.isnan(settled_at) or len(t) < 2:
        return ""
    span = float(t[-1] - t[0])
    if settled_at <= float(t[-1]) - SETTLED_TAIL * span:
        return ""
    return (f"within the {band:.0%} band only in the last {SETTLED_TAIL:.0%} of the run "
            f"(from {settled_at:.4g} s of {float(t[-1]):.4g} s): not known to stay there")


def output_metrics(t: np.ndarray, y: np.ndarray, r: float, u_lo: np.ndarray,
                   u_hi: np.ndarray, bound_share: np.ndarray, compute_s: np.ndarray,
                   band: float = 0.02, limits=(0.1, 0.9),
                   clip_share: np.ndarray | None = None) -> dict[str, object]:
    """Return the metrics of one output and its paired input.

    Parameters
    ----------
    t, y
        Sample times [s] and the output at them.
    r
        Reference.
    u_lo, u_hi
        Least and greatest applied input over each control interval.
    bound_share
        Share of each interval during which the input sat on a bound.
    clip_share
        Share of each interval during which the actuator clipped the input.
    compute_s
        Controller wall time per sample [s].
    band, limits
        Settling band and rise-time fractions.

    Returns
    -------
    dict
        Keys ``rise_time_s``, ``settling_time_s``, ``overshoot``, ``u_min``, ``u_max``,
        ``u_bound_share``, ``u_clip_share``, ``compute_time_s``, ``compute_per_step_us``
        (median), ``compute_p90_us``, ``rmse``, ``y_final`` and ``reasons`` (a list of why
        metrics are missing, or say too little: :func:`settled_late`).
    """
    rt = rise_time(t, y, r, limits)
    st = settling_time(t, y, r, band)
    reasons = [m.reason for m in (rt, st) if m.reason] + [settled_late(t, st.value, band)]
    reasons = [r for r in reasons if r]
    return {
        "rise_time_s": rt.value,
        "settling_time_s": st.value,
        "overshoot": overshoot(y, r),
        "u_min": float(np.min(u_lo)) if len(u_lo) else math.nan,
        "u_max": float(np.max(u_hi)) if len(u_hi) else math.nan,
        "u_bound_share": float(np.mean(bound_share)) if len(bound_share) else math.nan,
        "u_clip_share": (float(np.mean(clip_share)) if clip_share is not None and len(clip_share)
                         else math.nan),
        "compute_time_s": float(np.sum(compute_s)),
        "compute_per_step_us": float(np.median(compute_s) * 1e6) if len(compute_s) else math.nan,
        "compute_p90_us": float(np.quantile(compute_s, 0.9) * 1e6) if len(compute_s)
        else math.nan,
        "rmse": rmse(y, r),
        "y_final": float(y[-1]),
        "reasons": list(dict.fromkeys(reasons)),
    }
