"""The sampled closed loop as one compiled function (the compiled engine's core).

The same loop as :func:`bench.simulate.simulate`, step for step: at each sample the
controller's kernel is timed and called, the input it commands is held over the interval
through the *hold law* ``u = law(x, w)`` evaluated at every RK4 stage and clipped to the
bounds, and the interval is integrated by RK4 on ``nsub`` sub-steps, again with
``nsub_clip`` sub-steps when the clipped law touched a bound and with ``nsub_switch`` when
an input moved onto or off one inside the interval. The controller hands the loop the law:
a feedback-linearizing controller with ``fl_hold = "v"`` holds ``w = v`` and the plant's
``fl_input`` realises ``u = alpha(x) + beta(x) v`` (:func:`hold_input` otherwise holds
``w = u``); the loop itself knows nothing of feedback linearization.

**Timing.** ``time.perf_counter_ns`` cannot be called from nopython code. The step is
timed by :func:`bench.engine.timer.clock_ns`, a call of the C library's
``clock_gettime(CLOCK_MONOTONIC)``, the clock behind ``perf_counter_ns`` on Linux. It is
an opaque external call, so the compiler cannot move the step's work (which writes into
arrays) across it. Its own floor, an empty step timed the same way, is
:func:`timer_floor_ns`.
"""

from __future__ import annotations

import math

import numpy as np

from bench.engine.timer import clock_ns
from bench.kernels.base import kernel, template

#: How close to a bound counts as on it, relative to ``max(1, |bound|)``.
ON_BOUND = 1e-9


@kernel
def hold_input(x, w, p, u):
    """Write ``u = w``: the hold law of a controller that holds its input."""
    for i in range(u.shape[0]):
        u[i] = w[i]


@kernel
def no_check(data):
    """Return False: the QP check of a controller that solves none."""
    return False


@kernel
def _reset(cnt, ext):
    cnt[:] = 0
    for i in range(ext.shape[1]):
        ext[0, i] = ext[2, i] = math.inf
        ext[1, i] = ext[3, i] = -math.inf


@template
def _rk4(dyn, law, t0, x0, dt, n, w, p, pm, lim, cnt, ext, u, x, s, pert):
    """Integrate over ``dt`` from ``x0`` with ``n`` RK4 steps into ``x``.

    ``p`` are the parameters of the dynamics (the truth), ``pm`` those of the hold law
    (the controller's model). ``pert`` as for :func:`closed_loop`: where its disturbance
    is on, it is added to the clipped input at every stage at or after its start.

    ``s`` (5 x n_x, scratch) holds the stages' derivatives and a stage's state.

    The arithmetic of :func:`bench.integrate.rk4`, written with one evaluation of the
    right-hand side in the source (stage by stage), so that it is compiled once. At each
    stage the right-hand side is ``x' = f(t, x, clip(law(x, w)))``, counting clips and bound
    contacts per input: ``lim[i] = [u_min, at-or-below, clipped-below, u_max, at-or-above,
    clipped-above]``; ``cnt[0]`` the evaluations, ``cnt[1 + 3 i + (0, 1, 2)]`` the clips and
    the contacts with the lower and the upper bound of input ``i``; ``ext[:, i]`` the least
    and greatest applied input and the least and greatest law value. It is written into the
    stage loop, not called: a call handing seven arrays cost 150 ns of reference counting
    per evaluation, three times the plant's own arithmetic.
    """
    h = dt / n
    h2, h6 = 0.5 * h, h / 6.0
    nx = x0.shape[0]
    for j in range(nx):
        x[j] = x0[j]
    xs = s[4]
    t = t0
    for k in range(n):
        for st in range(4):
            if st == 0:
                tt = t
                for j in range(nx):
                    xs[j] = x[j]
            elif st < 3:
                tt = t + h2
                for j in range(nx):
                    xs[j] = x[j] + h2 * s[st - 1, j]
            else:
                tt = t + h
                for j in range(nx):
                    xs[j] = x[j] + h * s[2, j]
            law(xs, w, pm, u)
            cnt[0] += 1
            for i in range(u.shape[0]):
                ui = u[i]
                if ui < ext[2, i]:
                    ext[2, i] = ui
                if ui > ext[3, i]:
                    ext[3, i] = ui
                b_lo, at_lo, below, b_hi, at_hi, above = lim[i, 0], lim[i, 1], lim[i, 2], \
                    lim[i, 3], lim[i, 4], lim[i, 5]
                if ui <= at_lo:
                    if ui < below:
                        cnt[1 + 3 * i] += 1
                    if ui < b_lo:
                        ui = b_lo
                    elif ui > b_hi:  # a bound narrower than the tolerance: clip to it
                        if ui > above:
                            cnt[1 + 3 * i] += 1
                        ui = b_hi
                    cnt[2 + 3 * i] += 1
                elif ui >= at_hi:
                    if ui > above:
                        cnt[1 + 3 * i] += 1
                    if ui > b_hi:
                        ui = b_hi
                    cnt[3 + 3 * i] += 1
                u[i] = ui
                if ui < ext[0, i]:
                    ext[0, i] = ui
                if ui > ext[1, i]:
                    ext[1, i] = ui
            if pert[2] != 0.0 and tt >= pert[1]:  # the world's torque, after the actuator
                for i in range(u.shape[0]):
                    u[i] += pert[3 + i]
            dyn(tt, xs, u, p, s[st])
        for j in range(nx):
            x[j] = x[j] + h6 * (s[0, j] + 2.0 * (s[1, j] + s[2, j]) + s[3, j])
        t = t0 + h * (k + 1)


@kernel
def _touched(cnt, m):
    for i in range(m):
        if cnt[2 + 3 * i] > 0 or cnt[3 + 3 * i] > 0:
            return True
    return False


@kernel
def _switched(cnt, m):
    ne = cnt[0]
    for i in range(m):
        for c in (cnt[2 + 3 * i], cnt[3 + 3 * i]):
            if 0 < c < ne:
                return True
    return False


@template
def closed_loop(dyn, output, law, step, check, x0, r, p, pm, data, sampling, steps, lim,
                noise, pert, rec):
    """Run the loop over ``len(comp)`` samples, writing the records ``rec`` in place.

    ``p`` are the plant's parameters, for ``dyn`` and ``output`` (the truth integrated);
    ``pm`` the model's, for ``law`` and ``step`` (what the controller was built on).

    ``sampling = [dt, state_limit]``, ``steps = [nsub, nsub_clip, nsub_switch, use_v]``,
    ``lim`` as for :func:`_rk4`. ``noise`` (samples x n_x, or no rows: none) is added to
    the state the controller sees at each sample; ``pert = [delay, start, on, d_0 ..]``:
    the command (``u``, or ``v`` held) reaches the plant ``delay`` samples later (zeros
    before), and with ``on`` the disturbance ``d`` is added to the clipped input from
    ``start`` on (:mod:`bench.perturb`). ``rec`` holds ``X, Y, U_cmd, U_raw, U, U_lo, U_hi, L_lo,
    L_hi, clip_share, bound_share, V, comp, qp_it, flags`` (the fields of
    :class:`bench.simulate.Trajectory`; ``flags[k] = [converged, failed, fallback,
    inaccurate]``). The arguments are few on purpose: numba passes a call of more than
    about 25 arguments as a tuple, and a tuple holding kernels cannot be cached.

    Returns ``(m, code)``: the samples done and 0, ``-1`` if the state left the envelope
    at sample ``m`` (``X[m]`` is that state), or the controller's failure code (its
    sample ``m`` not recorded).
    """
    X, Y, U_cmd, U_raw, U, U_lo, U_hi, L_lo, L_hi, clip_share, bound_share, V, comp, qp_it, \
        flags = rec
    dt, state_limit = sampling[0], sampling[1]
    nsub, nsub_clip, nsub_switch, use_v = steps[0], steps[1], steps[2], steps[3] != 0
    n = comp.shape[0]
    nx, nu = x0.shape[0], U.shape[1]
    x = x0.copy()
    x_start = np.empty(nx)
    for j in range(nx):
        X[0, j] = x[j]
    s = np.empty((5, nx))
    cnt = np.zeros(1 + 3 * nu, dtype=np.int64)
    ext = np.empty((4, nu))
    u = np.empty(nu)
    u_cmd, u_raw, v = np.empty(nu), np.empty(nu), np.empty(nu)
    stats = np.zeros(4, dtype=np.int64)
    noisy = noise.shape[0] > 0
    xm = np.empty(nx)  # the state the controller sees, with noise
    delay = int(pert[0])
    nq = delay + 1
    fifo = np.zeros((nq, nu))  # the commands on their way, a ring
    wd = np.empty(nu)
    code = 0
    m = n
    for k in range(n):
        tk = k * dt
        xc = x
        if noisy:
            for j in range(nx):
                xm[j] = x[j] + noise[k, j]
            xc = xm
        t0 = clock_ns()
        err = step(tk, xc, r, pm, data, u_cmd, u_raw, v, stats)
        t1 = clock_ns()
        if err != 0:
            m, code = k, err
            break
        comp[k] = (t1 - t0) * 1e-9
        bad = check(data)  # after the step's time was taken: a measurement
        qp_it[k] = stats[0]
        flags[k, 0], flags[k, 1], flags[k, 2], flags[k, 3] = stats[1] != 0, stats[2] != 0, \
            stats[3] != 0, bad
        for i in range(nu):
            U_cmd[k, i] = u_cmd[i]
            U_raw[k, i] = u_raw[i]
            V[k, i] = v[i]
        w = v if use_v else u_cmd
        if delay > 0:  # what reaches the plant now was commanded delay samples ago
            for i in range(nu):
                fifo[k % nq, i] = w[i]
            kk = k - delay
            for i in range(nu):
                wd[i] = fifo[kk % nq, i] if kk >= 0 else 0.0
            w = wd
        # the input applied at the sample: the law there, clipped
        law(x, w, pm, u)
        for i in range(nu):
            U[k, i] = min(max(u[i], lim[i, 0]), lim[i, 3])
        for j in range(nx):
            x_start[j] = x[j]
        # the interval with nsub steps; again with nsub_clip if the clipped law touched a
        # bound, with nsub_switch if an input moved onto or off one (see simulate)
        n_pass, n_done = nsub, 0
        while n_pass > 0:
            _reset(cnt, ext)
            _rk4(dyn, law, tk, x_start, dt, n_pass, w, p, pm, lim, cnt, ext, u, x, s, pert)
            n_next = 0
            if n_done == 0:
                if nsub_switch > nsub and _touched(cnt, nu):
                    redo = nsub_switch if _switched(cnt, nu) else nsub_clip
                    if redo > nsub:
                        n_next = redo
            elif n_pass < nsub_switch and _switched(cnt, nu):  # the finer pass saw one
                n_next = nsub_switch
            n_done, n_pass = n_pass, n_next
        ne = cnt[0]
        for i in range(nu):
            U_lo[k, i], U_hi[k, i] = ext[0, i], ext[1, i]
            L_lo[k, i], L_hi[k, i] = ext[2, i], ext[3, i]
            clip_share[k, i] = cnt[1 + 3 * i] / ne
            bound_share[k, i] = (cnt[2 + 3 * i] + cnt[3 + 3 * i]) / ne
        big, total = 0.0, 0.0
        for j in range(nx):
            X[k + 1, j] = x[j]
            big = max(big, abs(x[j]))
            total += x[j]
        if not (big < state_limit and math.isfinite(total)):
            m, code = k + 1, -1
            break
    for kk in range(m + 1):
        output(X[kk], p, Y[kk])
    return m, code


@kernel
def _empty_step(t, x, r, p, data, u_cmd, u_raw, v, stats):
    return 0


@kernel
def timer_floor_ns(n):
    """Return the median of ``n`` timings of an empty step, timed as the loop times one [ns]."""
    out = np.empty(n)
    x, r, p = np.zeros(1), np.zeros(1), np.zeros(1)
    u_cmd, u_raw, v = np.zeros(1), np.zeros(1), np.zeros(1)
    stats = np.zeros(4, dtype=np.int64)
    data = (np.zeros(1),)
    for k in range(n):
        t0 = clock_ns()
        _empty_step(0.0, x, r, p, data, u_cmd, u_raw, v, stats)
        out[k] = clock_ns() - t0
    return np.median(out)
