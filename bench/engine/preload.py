"""What a pool's fork server imports so that its workers start ready to load compiled loops.

Importing this module readies numba's CPU target (its registries of typing and lowering,
:meth:`~numba.core.base.BaseContext.refresh`): 0.3-0.5 s that every worker paid again at its
first compiled loop, and that a worker forked from the server inherits done
(:data:`bench.experiments.pool.PRELOAD`).
"""

from numba.core.registry import cpu_target

cpu_target.target_context.refresh()
