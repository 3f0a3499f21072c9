"""The one way into the closed loop: the compiled engine or the Python one.

:func:`run` runs a plant and a controller in closed loop and returns a
:class:`bench.simulate.Trajectory`. ``engine`` is

``"compiled"``
    the whole sampled loop in machine code (numba): the plant's and the controller's
    kernels (:mod:`bench.kernels`) bound into :func:`bench.engine.loop.closed_loop`.
    A plant or controller without a compiled form is refused
    (:class:`~bench.kernels.base.NoCompiledForm`).
``"python"``
    the same loop and kernels, run by the interpreter
    (:func:`bench.engine.build.interpreted_loop`): one source for both engines. A run
    whose plant or controller has no compiled form (users' own, NMPC, the qpsolvers back
    ends, a run whose QPs are recorded) runs in :func:`bench.simulate.simulate`, the loop
    over the objects' methods, which runs anything that follows the protocols of
    :mod:`bench.plants.base` and :mod:`bench.controllers.base`.
``"auto"``
    compiled wherever every part of the run has a compiled form, else Python.

Either way the controller may be built on a *model* of the plant (``model``, a plant
object of the same class with other parameters, the config's ``[model]``): the
controller's set-up, its step's use of plant functions and the hold law take the model;
the dynamics integrated, the output and the state envelope are the plant's, the truth.
Without one the model is the plant itself.

The engine that ran (``compiled``, ``python``, or ``python-objects`` for the loop over the
objects' methods), the compiler's version and the seconds spent compiling (or loading the
compiled loop from the disk cache) are recorded on the trajectory.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

ENGINES = ("auto", "compiled", "python")
#: The engine a run records when it went through the loop over the objects' methods (the
#: Python engine's path for a run without a compiled form).
OBJECTS = "python-objects"


def compiled_form(plant, controller, bounds, reference, dt, model=None):
    """Return ``(plant_kernel, controller_kernel)``, or raise ``NoCompiledForm``.

    The controller is set up for the run on the way (its ``kernel`` calls its ``reset``), on
    ``model`` (default: the plant); the controller kernel's ``model_params`` are the model's.
    """
    from bench.kernels.base import NoCompiledForm

    model = plant if model is None else model
    if type(model) is not type(plant):
        raise ValueError(f"a model is a {type(plant).__name__} with other parameters, "
                         f"got a {type(model).__name__}")
    for what, obj in (("plant", plant), ("controller", controller)):
        name = getattr(obj, "name", obj)
        if not callable(getattr(obj, "kernel", None)):
            raise NoCompiledForm(f"{what} {name!r} has no compiled form")
        if "kernel" not in type(obj).__dict__:  # a subclass: its own methods are not compiled
            raise NoCompiledForm(f"{what} {name!r} is a {type(obj).__name__}, a subclass of a "
                                 f"class with a compiled form; its own methods have none")
    pk = plant.kernel()
    mk = pk if model is plant else model.kernel()
    ck = controller.kernel(model, mk, dt, bounds, np.asarray(reference, float))
    for name in ck.plant_functions:
        if isinstance(name, str):  # else a kernel of the controller's own (a stand-in)
            mk.function(name)
    # numba compiles a read-only array as another type, and pickling (to a pool's workers)
    # drops the flag: writable copies keep one compiled loop per kind in every process
    data = tuple(a.copy() if isinstance(a, np.ndarray) and not a.flags.writeable else a
                 for a in ck.data)
    return pk, dataclasses.replace(ck, data=data, model_params=mk.params)


def run(plant, controller, bounds, reference, dt: float, t_final: float, max_step: float,
        fl_hold: str = "u", clip_step: float | None = None, state_limit: float | None = None,
        switch_step: float | None = None, engine: str = "auto", model=None, perturb=None):
    """Run ``controller`` on ``plant`` in closed loop; see :func:`bench.simulate.simulate`.

    ``model``: the plant object the controller is built on (default: ``plant``).
    ``perturb``: the run's noise, delay and disturbance (a
    :class:`bench.perturb.Perturbation`; default none).

    Returns the :class:`~bench.simulate.Trajectory` with ``engine`` and ``compile_s`` set.
    """
    from bench import simulate as sim
    from bench.kernels.base import NoCompiledForm

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    limit = sim.STATE_LIMIT if state_limit is None else state_limit
    try:
        pk, ck = compiled_form(plant, controller, bounds, reference, dt, model)
    except NoCompiledForm:
        if engine == "compiled":
            raise
    else:
        return _run_compiled(plant, pk, ck, bounds, reference, dt, t_final, max_step,
                             fl_hold, clip_step, limit, switch_step,
                             interpreted=engine == "python", perturb=perturb)
    t0 = time.perf_counter()
    traj = sim.simulate(plant, controller, bounds, reference, dt, t_final, max_step, fl_hold,
                        clip_step, limit, switch_step, model, perturb)
    traj.engine, traj.loop_s = OBJECTS, time.perf_counter() - t0
    return traj


def is_cached(plant, controller, bounds, reference, dt: float, fl_hold: str,
              model=None) -> bool:
    """Whether the loop that :func:`run` would use is in the disk cache.

    A look: nothing is compiled, though the loop's module is written and imported.

    Raises ``NoCompiledForm`` if the run has no compiled form.
    """
    from bench.engine.build import bound_loop, source
    from bench.engine.build import is_cached as cached

    pk, ck = compiled_form(plant, controller, bounds, reference, dt, model)
    return cached(bound_loop(source(*_kernels(pk, ck, fl_hold))))


def compile_only(plant, controller, bounds, reference, dt: float, fl_hold: str,
                 model=None) -> float:
    """Compile (or load) the loop that :func:`run` would use, run nothing; return seconds.

    Raises ``NoCompiledForm`` if the run has no compiled form.
    """
    pk, ck = compiled_form(plant, controller, bounds, reference, dt, model)
    traj = _run_compiled(plant, pk, ck, bounds, reference, dt, dt, dt, fl_hold, None, 1e6,
                         None, samples=0)
    return traj.compile_s


def _limits(bounds) -> np.ndarray:
    """Per input ``[u_min, at-or-below, clipped-below, u_max, at-or-above, clipped-above]``."""
    from bench.engine.loop import ON_BOUND

    rows = []
    for lo, hi in zip(bounds.u_min, bounds.u_max):
        tl = ON_BOUND * max(1.0, abs(lo)) if math.isfinite(lo) else 0.0
        th = ON_BOUND * max(1.0, abs(hi)) if math.isfinite(hi) else 0.0
        rows.append([lo, lo + tl, lo - tl, hi, hi - th, hi + th])
    return np.array(rows, float).reshape(-1, 6)


def _kernels(pk, ck, fl_hold: str) -> tuple:
    """Return the kernels bound into the loop.

    Dynamics, output, FL law (or the held input), step, the plant functions the step
    calls, and the check.
    """
    from bench.engine.loop import hold_input, no_check

    law = pk.fl_input if ck.holds_v and fl_hold == "v" else hold_input
    return (pk.dynamics, pk.output, law, ck.step,
            [pk.function(f) if isinstance(f, str) else f for f in ck.plant_functions],
            ck.check or no_check)


def _run_compiled(plant, pk, ck, bounds, reference, dt, t_final, max_step, fl_hold,
                  clip_step, state_limit, switch_step, samples=None, interpreted=False,
                  perturb=None):
    """Run the loop of the kernels, compiled (or ``interpreted``); see :func:`run`.

    ``samples = 0``: none (compile only).
    """
    import numba

    from bench import simulate as sim
    from bench.engine.build import compiled_loop, interpreted_loop
    from bench.integrate import substeps
    from bench.perturb import NONE

    if fl_hold not in ("u", "v"):
        raise ValueError(f"fl_hold must be 'u' or 'v', got {fl_hold!r}")
    n = sim.intervals(t_final, dt) if samples is None else samples
    use_v = bool(ck.holds_v and fl_hold == "v")
    nsub = substeps(dt, max_step)
    if use_v:
        clip_step = max_step if clip_step is None else min(clip_step, max_step)
        nsub_clip = substeps(dt, clip_step)
        nsub_switch = substeps(dt, clip_step if switch_step is None
                               else min(switch_step, clip_step))
    else:  # a held input: the interval's right-hand side is smooth, nothing to redo
        nsub_clip = nsub_switch = nsub
    kernels = _kernels(pk, ck, fl_hold)
    if interpreted:
        run_loop, compile_s = interpreted_loop(*kernels), math.nan
    else:
        run_loop, compile_s = compiled_loop(*kernels)
    nx, nu, ny = plant.n_x, plant.n_u, plant.n_y
    r = np.asarray(reference, float).reshape(ny)
    x0 = np.array(plant.initial_state(), float)
    lim = _limits(bounds)

    def records(k):
        f = np.zeros
        return (f((k + 1, nx)), f((k + 1, ny)), *(f((k, nu)) for _ in range(10)), f(k),
                np.zeros(k, dtype=np.int64), np.zeros((k, 4), dtype=bool))

    pm = pk.params if ck.model_params is None else ck.model_params
    world = NONE if perturb is None else perturb
    aim = r if ck.reference is None else np.asarray(ck.reference, float).reshape(ny)
    args = (x0, aim, pk.params, pm, ck.data, np.array([dt, state_limit], float),
            np.array([nsub, nsub_clip, nsub_switch, int(use_v)], dtype=np.int64), lim)
    pert = world.loop_array(nu)
    t0 = time.perf_counter()
    run_loop(*args, np.zeros((0, nx)), pert, records(0))  # compiles, or loads: timed apart
    compile_s += time.perf_counter() - t0
    rec = records(n)
    noise = world.noise_samples(n, nx)
    t0 = time.perf_counter()
    m, code = run_loop(*args, noise, pert, rec)
    loop_s = time.perf_counter() - t0
    X, Y, U_cmd, U_raw, U, U_lo, U_hi, L_lo, L_hi, clip, bound, V, comp, qp_it, flags = rec
    status, diverged_at = "ok", math.nan
    if code == -1:
        status, diverged_at = "diverged", float(m * dt)
    elif code > 0:
        why = ck.failures[code - 1] if code <= len(ck.failures) else f"failure code {code}"
        status = f"controller failed at t={m * dt:g}: {why}"
    t = np.arange(n + 1) * dt
    cut = slice(0, m)
    traj = sim.Trajectory(t[: m + 1], X[: m + 1], Y[: m + 1], r, U_cmd[cut], U_raw[cut],
                          U[cut], U_lo[cut], U_hi[cut], L_lo[cut], L_hi[cut], clip[cut],
                          bound[cut], V[cut], comp[cut], qp_it[cut], flags[cut, 0],
                          flags[cut, 1], flags[cut, 2], status, diverged_at, flags[cut, 3])
    traj.engine, traj.compile_s, traj.loop_s = \
        "python" if interpreted else "compiled", compile_s, loop_s
    if not interpreted:
        traj.compiler = f"numba {numba.__version__}"
    return traj
