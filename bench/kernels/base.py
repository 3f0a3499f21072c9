"""What a plant or controller hands the compiled engine: its kernels and their data.

A **plant kernel** is a set of functions of arrays, each writing its result into the
last argument(s) (no allocation in the sampled loop), with the plant's parameters in a
float array ``p``:

``dynamics(t, x, u, p, xdot)``
    ``x' = f(t, x, u)``;
``output(x, p, y)``
    ``y = h(x)``;
``fl_state(x, p, z)``, ``linearizing_law(x, p, alpha, beta)``, ``fl_input(x, v, p, u)``
    the Brunovsky coordinates, ``(alpha(x), beta(x))`` and ``u = alpha + beta v``;
``sdc_error(x, x_ref, u_ref, p, A, B)``
    the state-dependent coefficients of the error dynamics (SDRE);
``ts_memberships(x, p, premise_range, h)``
    the Takagi-Sugeno rules' weights at ``x`` (MPC-TSF), for the model the plant's
    ``ts_model(premise_range)`` builds (the range is the controller's setting, a float).

A plant that lacks one leaves it ``None``; a controller that needs it has then no
compiled form on that plant.

A **controller kernel** is one function, called at each sample::

    code = step(*plant_functions, t, x, r, p, data, u_cmd, u_raw, v, stats)

``plant_functions`` are the plant kernel's functions the controller named (in
:attr:`ControllerKernel.plant_functions`), ``p`` the plant's parameters, ``data`` a
tuple of arrays made when the run is set up (constant matrices and the controller's
state, such as ``v(t_i - dt)``, updated in place). It writes the input it commands into
``u_cmd`` (after its own saturation), the input before that saturation into ``u_raw``,
the new input ``v`` of a feedback-linearizing controller into ``v`` (NaN otherwise), and
into the int array ``stats``: ``[qp_iterations, qp_converged, qp_failed, fallback]``.
It returns 0, or ``k > 0`` when the step failed for the reason
``ControllerKernel.failures[k - 1]`` (the run then ends, as a controller that raises
does on the Python engine). ``check(data)``, if given, returns whether the QP solved at
the last step missed its own optimality or feasibility test; the loop calls it after the
step's time is taken.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from numba import njit

_PACKAGE = Path(__file__).resolve().parent.parent


@functools.cache
def code_key() -> str:
    """Return a hash of bench's sources, its data (the paper's values) and numba's version.

    The one code hash: the compile cache's folder (:func:`cache_dir`) and the saved runs
    ``bench compare`` reuses both expire with it. All of bench's sources, not only the
    kernels': a kernel freezes the constants it imports (tolerances, iteration caps) into
    its machine code, and numba checks only a function's own file. The ``.csv`` files are
    the paper's values that ``bench compare`` sets beside its runs.
    """
    h = hashlib.sha256(numba.__version__.encode())
    for path in sorted(_PACKAGE.rglob("*")):
        if path.suffix in (".py", ".csv") and "__pycache__" not in path.parts:
            h.update(str(path.relative_to(_PACKAGE)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_problem() -> str | None:
    """Return why the compile cache cannot be written (``None``: it can)."""
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{folder}: {exc.strerror or exc}"
    if not os.access(folder, os.W_OK):
        return f"{folder}: not writable"
    return None


def cache_dir() -> Path:
    """Return where compiled kernels and the generated loops live.

    ``BENCH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/bench`` (``~/.cache/bench``); in it
    one folder per :func:`code_key`, so that an edit of any source cannot replay stale
    machine code (numba checks only a function's own file). numba's
    cache is pointed there (unless ``NUMBA_CACHE_DIR`` is set), before any kernel is
    decorated.
    """
    root = os.environ.get("BENCH_CACHE_DIR") or \
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bench"
    return Path(root) / code_key()


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(cache_dir())

#: The plant kernel functions, in the order :class:`PlantKernel` holds them.
PLANT_FUNCTIONS = ("dynamics", "output", "fl_state", "linearizing_law", "fl_input",
                   "sdc_error", "ts_memberships")


def kernel(fn):
    """Compile ``fn`` with numba (cached on disk); ``.py_func`` is the uncompiled original."""
    return njit(cache=True)(fn)


def template(fn):
    """Compile ``fn``, a kernel that takes other kernels as arguments, inlined where called.

    numba passes a kernel handed as an argument by its address in this process, and machine
    code holding an address cannot be cached. Inlined (numba's ``inline="always"``), the
    argument becomes the caller's own reference to the kernel, fixed at compile time: the
    loop that binds the kernels (:mod:`bench.engine.build`) can then be cached.
    """
    return njit(cache=True, inline="always")(fn)


class NoCompiledForm(Exception):
    """A plant or controller (or a setting of one) has no compiled form; the text says why."""


@dataclass(frozen=True)
class PlantKernel:
    """A plant's compiled form: its kernel functions (``None`` where absent) and parameters."""

    name: str
    params: np.ndarray
    dynamics: object
    output: object
    fl_state: object = None
    linearizing_law: object = None
    fl_input: object = None
    sdc_error: object = None
    ts_memberships: object = None

    def function(self, name: str):
        """Return the kernel function ``name``, or raise :class:`NoCompiledForm`."""
        fn = getattr(self, name, None)
        if fn is None:
            raise NoCompiledForm(f"plant {self.name!r} has no compiled {name}")
        return fn


@dataclass(frozen=True)
class ControllerKernel:
    """A controller's compiled form for one run (see the module docstring).

    Attributes
    ----------
    step : the per-sample kernel
    data : tuple of arrays handed to ``step`` (and ``check``) at every sample
    plant_functions : names of the plant kernel functions ``step`` takes first, in order
    holds_v : whether ``v`` is a new input realised by the plant's ``fl_input`` between
        samples (``fl_hold = "v"``); otherwise ``u_cmd`` is held
    check : ``check(data) -> bool`` or ``None`` (no QP to check)
    failures : the reasons of the step's nonzero return codes, in order
    """

    step: object
    data: tuple
    plant_functions: tuple[str, ...] = ()
    holds_v: bool = False
    check: object = None
    failures: tuple[str, ...] = ()
