"""Per-sample kernels: each algorithm written once, in a form numba compiles.

A *kernel* is a plain Python function on NumPy arrays and floats, decorated by
:func:`bench.kernels.base.kernel` (``numba.njit(cache=True)``). The compiled engine
(:mod:`bench.engine`) calls the compiled function; its uncompiled original is the
dispatcher's ``py_func``. A plant or controller offers its compiled form through a
``kernel`` method returning a :class:`~bench.kernels.base.PlantKernel` or
:class:`~bench.kernels.base.ControllerKernel`.
"""
