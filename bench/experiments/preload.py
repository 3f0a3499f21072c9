"""Imported by the fork server (:data:`bench.forkserver.PRELOAD`): the cached loops.

The parent names, in the environment variable :data:`ENV`, a file in a folder of its own
(made then, the user's alone) that it writes once it has read its config: pickled ``(config, run)``
pairs, one of each kind of compiled run it is about to hand to a pool
(:func:`bench.forkserver.preload_loops`). The server waits for it after its
imports, and loads the loops that are in the disk cache. Loaded here once, the loops are
in every worker forked from the server: a worker's first run started 0.3-0.4 s later when
the worker loaded its loop itself, each worker of each pool. Nothing here
raises: a loop not loaded is loaded by the run that needs it, as without this module.

It also keeps a worker quiet that is forked after its pool was taken down
(:func:`_quiet_late_worker`).
"""

from __future__ import annotations

import atexit
import os
import pickle
import sys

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
    # the parent removes the answer once read; killed before (a SIGKILL, a crash), it
    # cannot: the server's own exit (it ends with its parent) removes what is left
    atexit.register(_remove, path)
    try:
        with open(f"{answer}.tmp", "wb") as f:
            pickle.dump(cached, f)
        os.replace(f"{answer}.tmp", answer)  # whole or not there
    except Exception:  # noqa: BLE001 - no answer: the folder goes, and the parent looks
        _remove(path)
    for (cfg, spec), there in zip(pairs, cached):
        if there:  # the others are compiled before the runs (pool.warm)
            _compile_pair(cfg, spec)


def _quiet_late_worker(kind, value, tb) -> None:
    """``sys.excepthook`` of the server's children: silent on a worker forked too late.

    A Ctrl-C while a pool starts its workers: the parent takes the pool down while the
    server is still forking a worker for it. That worker cannot read what it was to run:
    the pool's semaphores are unlinked (``SemLock._rebuild``, ``FileNotFoundError``), or
    the parent stopped writing its process object (``UnpicklingError: pickle data was
    truncated``, or ``EOFError``), and the server's child printed the traceback under
    bench's one-line message (6 times in 12 Ctrl-C 2.2 s into ``bench run
    configs/flexjoint_caseB.toml``; the second kind 2 in 25 into the sweep). Such a worker
    never ran anything, and a pool that still wanted it finds it dead and says so in its
    runs' status. Every other error is printed as before, one raised while the process
    object is read too (a module that does not import: ``ModuleNotFoundError``).
    """
    frames, t = [], tb
    while t is not None:
        frames.append(t.tb_frame.f_code)
        t = t.tb_next

    def at(code, name, module):
        return code.co_name == name and code.co_filename.endswith(
            os.path.join("multiprocessing", module))

    late = bool(frames) and (
        issubclass(kind, FileNotFoundError) and at(frames[-1], "__setstate__", "synchronize.py")
        or issubclass(kind, (pickle.UnpicklingError, EOFError))
        and at(frames[-1], "_main", "spawn.py"))
    if not late:
        sys.__excepthook__(kind, value, tb)


def _in_fork_server() -> bool:
    """Whether this module is being imported by multiprocessing's fork server (its preload)."""
    frame = sys._getframe()
    while frame is not None:
        code = frame.f_code
        if code.co_name == "main" and code.co_filename.endswith(
                os.path.join("multiprocessing", "forkserver.py")):
            return True
        frame = frame.f_back
    return False


_load()
if _in_fork_server():  # not in a process that imports this module for its functions
    sys.excepthook = _quiet_late_worker  # the server's, so every child's it forks
