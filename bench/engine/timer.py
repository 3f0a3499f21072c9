"""A nanosecond clock callable from compiled code: ``clock_gettime(CLOCK_MONOTONIC)``.

``time.perf_counter_ns`` is that clock on Linux, but nopython code cannot call Python.
:func:`clock_ns` is a numba intrinsic that calls the C library's ``clock_gettime``
directly (declared as an external symbol, so the compiled code stays cacheable); called
from Python it is ``time.perf_counter_ns``.
"""

from __future__ import annotations

import time

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, overload

#: ``CLOCK_MONOTONIC`` on Linux.
CLOCK_MONOTONIC = 1


def clock_ns() -> int:
    """Return the monotonic clock in nanoseconds (``time.perf_counter_ns``)."""
    return time.perf_counter_ns()


@intrinsic
def _clock_gettime_ns(typingctx):
    def codegen(context, builder, signature, args):
        i64, i32 = ir.IntType(64), ir.IntType(32)
        timespec = ir.LiteralStructType([i64, i64])
        fnty = ir.FunctionType(i32, [i32, timespec.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        ts = cgutils.alloca_once(builder, timespec)
        builder.call(fn, [ir.Constant(i32, CLOCK_MONOTONIC), ts])
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)

    return types.int64(), codegen


@overload(clock_ns)
def _clock_ns_compiled():
    return lambda: _clock_gettime_ns()
