"""The sampled closed loop: the plant integrated between samples, the controller at samples.

At each sample ``t_k = k dt`` the controller sees the state and returns ``u``
(and, if it linearizes by feedback, ``v``). Between samples one of two things
is held, the config's ``experiment.fl_hold``:

``"u"``
    ``u_k`` computed at the sample and held (a zero-order hold on the torque),
    as any digital controller applies its output. Every controller runs so.
``"v"``
    for feedback-linearizing controllers, ``v_k`` held and the law
    ``u(t) = alpha(x(t)) + beta(x(t)) v_k`` evaluated continuously inside the
    plant integration: an inner loop much faster than the MPC, under which
    ``z`` follows the linear chain exactly. The controller hands the loop that law
    (its ``hold_law()``, the plant's ``fl_input``); a controller without one holds ``u``.

Either way the applied input is the commanded one clipped to the bounds: the
actuator saturates. Clipping is recorded (``u_cmd`` beside ``u``, and per
interval the share of the integration's evaluations at which it acted). The
controller's wall time is measured with ``perf_counter_ns`` around its
``step`` call only, so that plant integration is not counted as compute time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bench.controllers.base import Controller, InputBounds
from bench.integrate import rk4, substeps
from bench.plants.base import Plant

#: A state entry beyond this magnitude ends the run as diverged.
STATE_LIMIT = 1e6


@dataclass
class Trajectory:
    """A closed-loop run, sampled at the control instants.

    Arrays have one row per sample ``k = 0 .. n-1`` (states also at ``t_n``, the end).

    Attributes
    ----------
    t : (n + 1,) sample times [s]
    x : (n + 1, n_x) states
    y : (n + 1, n_y) outputs
    r : (n_y,) reference
    u_cmd : (n, n_u) input returned by the controller
    u_raw : (n, n_u) the controller's input before its own saturation (equal to ``u_cmd``
        for controllers that apply none)
    u : (n, n_u) input applied at the sample (``u_cmd`` clipped)
    u_lo, u_hi : (n, n_u) least and greatest applied input over each interval
    u_law_lo, u_law_hi : (n, n_u) least and greatest input *before* clipping over each
        interval: the commanded ``u`` when ``u`` is held, the linearizing law
        ``alpha(x(t)) + beta(x(t)) v`` at every stage when ``v`` is held
    clip_share : (n, n_u) share of the interval's input evaluations that were clipped
        (by more than 1e-9)
    bound_share : (n, n_u) share of them at which the applied input sat on a bound
        (clipped, or within 1e-9 of the bound)
    v : (n, n_u) the new input ``v`` (NaN for controllers without one)
    compute_s : (n,) controller wall time per sample [s]
    qp_iterations : (n,) QP iterations per sample
    qp_converged : (n,) whether each QP met its stopping test
    qp_failed : (n,) whether the QP back end failed (the controller kept its previous input)
    fallback : (n,) whether the controller's own method failed and a slower one answered
    qp_inaccurate : (n,) whether the QP's solution missed the QP's own optimality or
        feasibility test (see :func:`bench.qp.problem.kkt_residuals`)
    status : ``"ok"``, ``"diverged"``, or why the run ended early
    diverged_at : when the state left the envelope [s] (NaN if it did not)
    engine : ``"compiled"``, ``"python"`` (the kernels interpreted) or ``"python-objects"``
        (this module's loop over the objects' methods): what ran it (:mod:`bench.engine`)
    compile_s : seconds spent compiling the loop, or loading it from the disk cache (NaN on
        the Python engine, which compiles nothing)
    compiler : the compiler and its version (empty for the Python engine)
    loop_s : wall time of the sampled loop, integration included [s]: the Python engine's
        whole :func:`simulate`, the compiled engine's call of its loop (without the
        controller's set-up and the compiler)
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    u_cmd: np.ndarray
    u_raw: np.ndarray
    u: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    u_law_lo: np.ndarray
    u_law_hi: np.ndarray
    clip_share: np.ndarray
    bound_share: np.ndarray
    v: np.ndarray
    compute_s: np.ndarray
    qp_iterations: np.ndarray
    qp_converged: np.ndarray
    qp_failed: np.ndarray
    fallback: np.ndarray
    status: str = "ok"
    diverged_at: float = math.nan
    qp_inaccurate: np.ndarray | None = None
    engine: str = "python-objects"
    compile_s: float = math.nan
    compiler: str = ""
    loop_s: float = math.nan

    def __post_init__(self):
        if self.qp_inaccurate is None:
            self.qp_inaccurate = np.zeros(len(self.qp_failed), dtype=bool)


_ON_BOUND = 1e-9
#: How far ``t_final / dt`` may be from a whole number, relative to it, and still count as one.
_WHOLE = 1e-9


def intervals(t_final: float, dt: float) -> int:
    """Return the number of control intervals in a run of length ``t_final``.

    Raises
    ------
    ValueError
        ``("t_final", expected, t_final)`` if ``t_final`` is not a whole number of intervals
        ``dt`` (to a relative 1e-9 of the count, so that 100.0 / 0.01 passes); ``expected``
        names the two nearest valid lengths. Nothing is rounded.
    """
    q = t_final / dt
    n = round(q) if math.isfinite(q) else 0
    if n >= 1 and abs(q - n) <= _WHOLE * n:
        return int(n)
    if not math.isfinite(q):
        raise ValueError("t_final", f"a finite number of intervals dt = {dt:g}", t_final)
    below, above = max(math.floor(q), 1), max(math.ceil(q), 1)
    near = f"{below * dt:.12g}" if below == above else f"{below * dt:.12g} or {above * dt:.12g}"
    raise ValueError("t_final", f"a whole number of intervals dt = {dt:g} (t_final / dt = "
                     f"{q:.12g}; the nearest valid lengths are {near})", t_final)


def _floats(a) -> tuple[float, ...]:
    """Return an input vector (an array, or any sequence) as a tuple of floats."""
    return tuple(a.ravel().tolist()) if isinstance(a, np.ndarray) else tuple(map(float, a))


def _tol(bound: float) -> float:
    """How close to a bound counts as on it; an infinite bound is never reached."""
    return _ON_BOUND * max(1.0, abs(bound)) if math.isfinite(bound) else 0.0


def _tolerances(bounds: InputBounds) -> list[tuple[float, float, float, float]]:
    """Per input, ``(u_min, u_max, tolerance at u_min, tolerance at u_max)``."""
    return [(lo, hi, _tol(lo), _tol(hi)) for lo, hi in zip(bounds.u_min, bounds.u_max)]


def _disturbed(world, t, u):
    """Return the input the plant gets at ``t``: ``u``, plus the disturbance where it acts."""
    if world is None or t < world.start:
        return u
    return [a + d for a, d in zip(u, world.disturbance)]


class _Delay:
    """The commands on their way to the plant: what comes out was put in ``delay`` earlier.

    Before the first command arrives, what comes out is the input of rest (zeros).
    """

    def __init__(self, delay: int, n_u: int):
        from collections import deque

        self.queue = deque([(0.0,) * n_u] * delay)

    def __call__(self, w):
        """Put in this sample's command ``w``; return the one that reaches the plant now."""
        if not self.queue:
            return w
        self.queue.append(w)
        return self.queue.popleft()


class _InnerLoop:
    """Right-hand side with ``u = clip(alpha(x) + beta(x) v)`` evaluated at every stage.

    It also records, per input, how often the clip acted or the input sat on a
    bound (the lower and the upper one apart), and the least and greatest applied
    input over the interval.
    """

    def __init__(self, plant, bounds: InputBounds, law, world=None):
        self.plant, self.bounds = plant, bounds
        self.v = None
        self._world = world if world is not None and world.disturbed else None
        m = plant.n_u
        self._fl, self._dyn = law, plant.dynamics
        # per input: (bound, at or below it within the tolerance, clipped below it) for the
        # lower bound, likewise for the upper one
        self._limits = [(lo, lo + tl, lo - tl, hi, hi - th, hi + th)
                        for lo, hi, tl, th in _tolerances(bounds)]
        self._rng = range(m)
        #: The right-hand side to integrate: with no bounds nothing can be clipped.
        self.rhs = self._bounded if bounds.active else self._free
        self.reset_stats()

    def reset_stats(self):
        m = self.plant.n_u
        self.n_eval = 0
        self.n_clip, self.n_at_lo, self.n_at_hi = [0] * m, [0] * m, [0] * m
        self.lo, self.hi = [math.inf] * m, [-math.inf] * m
        self.law_lo, self.law_hi = [math.inf] * m, [-math.inf] * m

    def _free(self, t, x):
        u = self._fl(x, self.v)
        self.n_eval += 1
        lo, hi = self.lo, self.hi
        for i in self._rng:
            ui = u[i]
            if ui < lo[i]:
                lo[i] = ui
            if ui > hi[i]:
                hi[i] = ui
        return self._dyn(t, x, _disturbed(self._world, t, u))

    def _bounded(self, t, x):
        u = list(self._fl(x, self.v))
        self.n_eval += 1
        lo, hi, law_lo, law_hi = self.lo, self.hi, self.law_lo, self.law_hi
        for i, (b_lo, at_lo, below, b_hi, at_hi, above) in enumerate(self._limits):
            ui = u[i]
            if ui < law_lo[i]:
                law_lo[i] = ui
            if ui > law_hi[i]:
                law_hi[i] = ui
            if ui <= at_lo:
                if ui < below:
                    self.n_clip[i] += 1
                if ui < b_lo:
                    u[i] = ui = b_lo
                elif ui > b_hi:  # a bound narrower than the tolerance: clip to it all the same
                    if ui > above:
                        self.n_clip[i] += 1
                    u[i] = ui = b_hi
                self.n_at_lo[i] += 1
            elif ui >= at_hi:
                if ui > above:
                    self.n_clip[i] += 1
                if ui > b_hi:
                    u[i] = ui = b_hi
                self.n_at_hi[i] += 1
            if ui < lo[i]:
                lo[i] = ui
            if ui > hi[i]:
                hi[i] = ui
        return self._dyn(t, x, _disturbed(self._world, t, u))

    def touched(self) -> bool:
        """Whether the applied input sat on a bound at some evaluation since the reset."""
        return any(self.n_at_lo) or any(self.n_at_hi)

    @property
    def n_bound(self) -> list[int]:
        """Per input, the evaluations at which the applied input sat on a bound."""
        return [a + b for a, b in zip(self.n_at_lo, self.n_at_hi)]

    def switched(self) -> bool:
        """Whether some input moved between inside, on the lower and on the upper bound.

        Over the evaluations since :meth:`reset_stats`. If every input kept one of the
        three at every stage, the applied input was one smooth expression throughout (the
        law, or a constant bound) and RK4 kept its order; if not, the right-hand side had
        a kink inside the interval.
        """
        ne = self.n_eval
        return any(0 < c < ne for c in (*self.n_at_lo, *self.n_at_hi))


def simulate(plant: Plant, controller: Controller, bounds: InputBounds, reference,
             dt: float, t_final: float, max_step: float, fl_hold: str = "u",
             clip_step: float | None = None, state_limit: float = STATE_LIMIT,
             switch_step: float | None = None, model: Plant | None = None,
             perturb=None) -> Trajectory:
    """Run ``controller`` on ``plant`` in closed loop from ``t = 0`` to ``t_final``.

    Parameters
    ----------
    plant, controller
        The plant and a controller not yet reset for this run.
    model
        The plant object the controller is built on (its ``reset``, and through it the
        hold law); default ``plant``. The dynamics integrated, the output and the state
        envelope are always ``plant``'s: the truth.
    bounds
        Input bounds, applied by the controller and by the actuator (clipping).
    reference
        Constant output reference ``r``, one entry per output.
    dt
        Control interval [s].
    t_final
        End time [s]: a whole number of intervals ``dt`` (:func:`intervals`), the run's
        number of samples; anything else is refused, never rounded.
    max_step
        Largest RK4 sub-step inside an interval [s].
    clip_step
        With ``fl_hold = "v"``: largest sub-step in an interval where the linearizing
        law reached a bound (default ``max_step``). The interval is first integrated
        with ``max_step``; if the law touched a bound at any stage it is integrated
        again from its start with ``clip_step``: a torque held on a bound drives the
        plant's own dynamics, which may need a finer step than the linearized chain.
    switch_step
        With ``fl_hold = "v"``: largest sub-step in an interval where, at some stage, an
        input moved between inside the bounds and on one (default ``clip_step``). There
        the right-hand side has a kink inside the interval and RK4 drops to first order.
        The pass with ``max_step`` decides; if it saw no move but the pass with
        ``clip_step`` does, the interval is integrated a third time with ``switch_step``.
    state_limit
        The envelope: a state entry beyond this magnitude (or not finite) stops the run
        at that sample with status ``"diverged"``.
    fl_hold
        ``"u"`` or ``"v"``, see the module docstring.
    perturb
        The run's measurement noise, input delay and disturbance
        (:class:`bench.perturb.Perturbation`, :mod:`bench.perturb`); default none.

    Returns
    -------
    Trajectory
        With ``status`` other than ``"ok"`` if the run diverged or the controller
        failed; the arrays then stop at that sample.
    """
    if fl_hold not in ("u", "v"):
        raise ValueError(f"fl_hold must be 'u' or 'v', got {fl_hold!r}")
    n = intervals(t_final, dt)
    nsub = substeps(dt, max_step)
    clip_step = max_step if clip_step is None else min(clip_step, max_step)
    nsub_clip = substeps(dt, clip_step)
    nsub_switch = substeps(dt, clip_step if switch_step is None else min(switch_step, clip_step))
    r = np.asarray(reference, float).reshape(plant.n_y)
    nu = plant.n_u
    t = np.arange(n + 1) * dt
    tl = t.tolist()  # plain floats for the loop: numpy scalars cost more in arithmetic
    # per-sample rows go into lists (a numpy row assignment costs about a microsecond
    # each, a dozen times per sample) and become arrays once, at the end
    X, U_cmd, U, U_lo, U_hi, V, L_lo, L_hi, U_raw, clip_share, bound_share = \
        ([] for _ in range(11))
    comp, qp_it, qp_ok, qp_bad, fell_back, qp_off = [], [], [], [], [], []
    diverged_at = math.nan
    nan_v = (math.nan,) * nu
    controller.reset(plant if model is None else model, dt, bounds)
    from bench.qp import hildreth

    hildreth.ready()  # Hildreth's compiled solve loaded (else at the first timed QP)
    # the law that realises a held v between samples is the controller's to hand over
    law = controller.hold_law() if callable(getattr(controller, "hold_law", None)) else None
    from bench.perturb import NONE

    world = NONE if perturb is None else perturb
    noise = world.noise_samples(n, plant.n_x).tolist() if world.noisy else None
    delayed = _Delay(world.delay, nu)
    dist = world if world.disturbed else None
    inner = _InnerLoop(plant, bounds, law, world) if fl_hold == "v" and law is not None \
        else None
    x = list(plant.initial_state())
    X.append(x)
    status = "ok"
    dyn = plant.dynamics
    perf = time.perf_counter_ns
    active = bounds.active
    limits = _tolerances(bounds)
    zeros = [0.0] * nu
    for k in range(n):
        tk = tl[k]
        xa = np.array(x) if noise is None else np.array(x) + np.array(noise[k])
        try:
            t0 = perf()
            res = controller.step(tk, xa, r)
            comp.append((perf() - t0) * 1e-9)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
            status = f"controller failed at t={tk:g}: {exc}"
            break
        u_cmd = _floats(res.u)
        U_cmd.append(u_cmd)
        U_raw.append(u_cmd if res.u_raw is None else _floats(res.u_raw))
        qp_it.append(res.qp_iterations)
        qp_ok.append(res.qp_converged)
        qp_bad.append(res.qp_failed)
        fell_back.append(res.fallback)
        qp_off.append(res.inaccurate())  # after the step's time was taken: a measurement
        V.append(nan_v if res.v is None else _floats(res.v))
        if inner is not None and res.v is not None:
            inner.v = delayed(V[-1])
            inner.reset_stats()
            U.append(bounds.clip(law(x, inner.v)))
            x0 = x
            x = rk4(inner.rhs, tk, x0, dt, nsub)
            if nsub_switch > nsub and inner.touched():
                redo = nsub_switch if inner.switched() else nsub_clip
                if redo > nsub:
                    inner.reset_stats()
                    x = rk4(inner.rhs, tk, x0, dt, redo)
                    if redo < nsub_switch and inner.switched():  # the finer pass saw one
                        inner.reset_stats()
                        x = rk4(inner.rhs, tk, x0, dt, nsub_switch)
            U_lo.append(inner.lo)
            U_hi.append(inner.hi)
            if active:
                L_lo.append(inner.law_lo)
                L_hi.append(inner.law_hi)
            else:
                L_lo.append(inner.lo)
                L_hi.append(inner.hi)
            ne = inner.n_eval
            clip_share.append([c / ne for c in inner.n_clip])
            bound_share.append([b / ne for b in inner.n_bound])
        else:
            u_cmd = delayed(u_cmd)  # from here on: the command that reaches the plant now
            ua = bounds.clip(u_cmd) if active else u_cmd
            U.append(ua)
            U_lo.append(ua)
            U_hi.append(ua)
            L_lo.append(u_cmd)
            L_hi.append(u_cmd)
            if active:
                clip_share.append([float(abs(a - c) > _ON_BOUND * max(1.0, abs(a)))
                                   for a, c in zip(ua, u_cmd)])
                bound_share.append([float(a != c or abs(a - lo) <= t_lo or abs(a - hi) <= t_hi)
                                    for a, c, (lo, hi, t_lo, t_hi) in zip(ua, u_cmd, limits)])
            else:  # nothing to clip, no bound to sit on
                clip_share.append(zeros)
                bound_share.append(zeros)
            x = rk4(lambda tt, xx, ua=ua: dyn(tt, xx, _disturbed(dist, tt, ua)), tk, x, dt,
                    nsub)
        X.append(x)
        # every entry below the limit, and none NaN (a NaN passes max, not the sum)
        if not (max(map(abs, x)) < state_limit and math.isfinite(sum(x))):
            status, diverged_at = "diverged", float(t[k + 1])
            break
    m = len(U)

    def arr(rows, dtype=float):
        return np.array(rows, dtype=dtype).reshape(m, nu)

    X = np.array(X, float).reshape(-1, plant.n_x)[: m + 1]
    Y = np.array([plant.output(xi) for xi in X]).reshape(m + 1, plant.n_y)
    return Trajectory(t[: m + 1], X, Y, r, arr(U_cmd), arr(U_raw), arr(U), arr(U_lo),
                      arr(U_hi), arr(L_lo), arr(L_hi), arr(clip_share), arr(bound_share),
                      arr(V), np.array(comp[:m]), np.array(qp_it[:m], dtype=np.int64),
                      np.array(qp_ok[:m], dtype=bool), np.array(qp_bad[:m], dtype=bool),
                      np.array(fell_back[:m], dtype=bool),
                      status, diverged_at, np.array(qp_off[:m], dtype=bool))
