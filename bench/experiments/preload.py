"""Imported by the fork server (:data:`bench.forkserver.PRELOAD`): the cached loops.

The parent names, in the environment variable :data:`ENV`, a file in a folder of its own
(made then, the user's alone) that it writes once it has read its config: pickled ``(config, run)``
pairs, one of each kind of compiled run it is about to hand to a pool
(:func:`bench.forkserver.preload_loops`). The server waits for it after its
imports, and loads the loops that are in the disk cache. Loaded here once, the loops are
in every worker forked from the server: a worker's first run started 0.3-0.4 s later when
the worker loaded its loop itself, each worker of each pool. Nothing here
raises: a loop not loaded is loaded by the run that needs it, as without this module.
"""

from __future__ import annotations

import os
import pickle

from bench.forkserver import ANSWER, ENV, _remove

#: How long the server waits for the file [s], its parent alive (it is written before the
#: parent's first pool, which waits for the server).
WAIT_S = 600.0


def _load() -> None:
    named = os.environ.pop(ENV, None)
    if not named:
        return
    import time

    pid, _, path = named.partition(":")
    if not os.path.basename(os.path.dirname(path)).startswith("bench-preload-"):
        return  # not a name bench gave
    t0 = time.monotonic()
    while not os.path.exists(path):  # the parent reads its config meanwhile
        if not pid.isdigit() or os.getppid() != int(pid) or time.monotonic() - t0 > WAIT_S:
            _remove(path)  # its folder: the parent is gone (a SIGKILL), or never wrote it
            return
        time.sleep(0.005)
    try:
        with open(path, "rb") as f:
            pairs = pickle.load(f)
        os.unlink(path)
    except Exception:  # noqa: BLE001 - a cache: the runs load their loops
        _remove(path)  # and the folder: the parent then looks itself
        return
    if not pairs:
        _remove(path)
        return
    from bench.experiments.pool import _cached, _compile_pair, _pin_blas_threads

    # one BLAS thread, as in every worker: a BLAS thread pool started here would be forked
    # into each worker without its threads
    _pin_blas_threads()
    cached = [_cached(cfg, spec) for cfg, spec in pairs]
    answer = os.path.join(os.path.dirname(path), ANSWER)
    try:
        with open(f"{answer}.tmp", "wb") as f:
            pickle.dump(cached, f)
        os.replace(f"{answer}.tmp", answer)  # whole or not there
    except Exception:  # noqa: BLE001 - no answer: the folder goes, and the parent looks
        _remove(path)
    for (cfg, spec), there in zip(pairs, cached):
        if there:  # the others are compiled before the runs (pool.warm)
            _compile_pair(cfg, spec)


_load()
