"""The kernels as Python runs them: one source for both engines.

A kernel is a numba dispatcher whose ``py_func`` is the function as written. Calling
``py_func`` alone is not enough: the kernels it calls (its module's globals, or the
attributes of a kernel module it imported) are dispatchers too, and a dispatcher called
from Python runs machine code. :func:`interpreted` returns the function with every such
reference replaced by the interpreted version of that kernel, all the way down, so that
the Python engine (:func:`bench.engine.run` with ``engine = "python"``) runs exactly the
code the compiled engine compiles, and a user can step through it in a debugger.

Each kernel module gets one copy of its globals, in which its kernels and the kernel
modules it imports are replaced (:class:`_ModuleView`); the copies are made once per
process.
"""

from __future__ import annotations

import types

from numba.core.dispatcher import Dispatcher

#: What is looked into: modules of bench (a kernel module imports kernels from these).
_PACKAGE = "bench."

_FUNCTIONS: dict = {}  # dispatcher -> its interpreted function
_GLOBALS: dict[str, dict] = {}  # module name -> the globals its interpreted functions see


def interpreted(fn):
    """Return kernel ``fn`` interpreted, calling the interpreted kernels it calls.

    Anything else (a plain function, a constant) is returned as it is.
    """
    if not isinstance(fn, Dispatcher):
        return fn
    hit = _FUNCTIONS.get(fn)
    if hit is not None:
        return hit
    py = fn.py_func
    out = types.FunctionType(py.__code__, _globals_of(py), py.__name__, py.__defaults__,
                             py.__closure__)
    out.__kwdefaults__, out.__doc__ = py.__kwdefaults__, py.__doc__
    out.__module__, out.__qualname__ = py.__module__, py.__qualname__
    out.__wrapped__ = py
    _FUNCTIONS[fn] = out
    return out


def _globals_of(py) -> dict:
    """Return the globals of ``py``'s module with its kernels interpreted (made once)."""
    name = py.__module__
    g = _GLOBALS.get(name)
    if g is not None:
        return g
    g = _GLOBALS[name] = dict(py.__globals__)  # registered first: kernels refer to each other
    for k, v in list(g.items()):
        if isinstance(v, Dispatcher):
            g[k] = interpreted(v)
        elif isinstance(v, types.ModuleType) and v.__name__.startswith(_PACKAGE):
            g[k] = _ModuleView(v)
    return g


class _ModuleView:
    """A kernel module as an interpreted function sees it: its kernels interpreted."""

    def __init__(self, module: types.ModuleType):
        self._module = module

    def __getattr__(self, name: str):
        value = getattr(self._module, name)
        if isinstance(value, Dispatcher):
            return interpreted(value)
        if isinstance(value, types.ModuleType) and value.__name__.startswith(_PACKAGE):
            return _ModuleView(value)
        return value
