"""The fork server the pools' workers come from: started early, told the runs to come.

Kept out of :mod:`bench.experiments` (its imports of the configs, controllers and SciPy
take 0.45 s): ``bench run`` and ``bench robust`` start the server first thing, so that
the server's imports (0.9 s) run beside this process's own, its reading and its check,
and not after them.
The server then waits for :func:`preload_loops` to name the runs to come, says which of
their compiled loops are in the disk cache (:func:`_take_answer`) and loads those
(:mod:`bench.experiments.preload`), before it forks any worker. The pools
(:mod:`bench.experiments.pool`) take their context from :func:`_context`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

#: The environment variable that names the parent and the file, ``<pid>:<path>``
#: (:func:`start_workers_early`; the server removes it once read).
ENV = "BENCH_PRELOAD_LOOPS"
#: The server's answer, beside the file it read: whether each kind's loop was in the disk
#: cache (a pickled list of bools, in the file's order), so that the parent need not look
#: itself (that imports numba; :func:`bench.experiments.pool._is_cached`). The parent
#: removes it, with the folder, once read; if the parent was killed before, the
#: server's exit does.
ANSWER = "cached.pkl"


#: The start method of the worker processes: ``forkserver`` where there is one (Linux; the
#: default from Python 3.14 on), else ``spawn``. Not ``fork``: the parent has threads (the
#: progress bar's), and a process forked while one of them holds a lock can hang.
START_METHOD = "forkserver" if os.name == "posix" and __import__("sys").platform != "darwin" \
    else "spawn"


def _context(pool: bool = True):
    """Return the multiprocessing context of the pools (:data:`START_METHOD`).

    For a ``pool`` to start now: the fork server waits for :func:`preload_loops` no longer,
    and its answer is taken (:func:`_take_answer`).
    """
    import multiprocessing

    ctx = multiprocessing.get_context(START_METHOD)
    if START_METHOD == "forkserver":
        ctx.set_forkserver_preload(list(PRELOAD))
        _ensure_forkserver()
        if pool:
            preload_loops()
            _take_answer()  # the server answers before it forks: its folder goes now
    return ctx


#: What the fork server imports once, for every worker forked from it: bench's loop and
#: numba besides the modules a run unpickles (numba's import is 0.3 s a worker). No more:
#: the first pool waits for the server's imports, which the parent's reading and checking
#: of the config (0.8-1.1 s) barely hide; matplotlib (0.7 s) or numba's CPU target (0.4 s)
#: there made every run start later by as much as each worker saved. Last, the compiled
#: loops of the runs to come, once the parent has named them (:mod:`bench.experiments.preload`,
#: :func:`preload_loops`): ``bench run`` names them before its check, which hides their
#: loading (0.25 s a loop) on a sweep.
PRELOAD = ("__main__", "bench.experiments", "bench.engine.build", "bench.kernels.flexjoint",
           "bench.kernels.twolink", "bench.kernels.mpc_fl", "bench.experiments.preload")


def start_workers_early(jobs: int) -> None:
    """Start the fork server now, so that its imports overlap this process's reading and check.

    :func:`bench.experiments.pool.run_many`'s pools fork their workers from it; started
    at the first pool instead, its 0.8 s of imports came after the check, before any run.
    The server then waits for :func:`preload_loops` to name the runs to come (or for the
    first pool), and loads their compiled loops (:mod:`bench.experiments.preload`). Does
    nothing for one job or without a fork server.
    """
    global _PRELOAD_PATH
    if jobs <= 1 or START_METHOD != "forkserver":
        return
    import atexit
    import tempfile
    from multiprocessing import forkserver

    if getattr(forkserver._forkserver, "_forkserver_pid", None) is None:  # not running yet
        import secrets

        # a folder made only when the runs are named (nothing is left if this process is
        # killed before), of a name nobody can guess, this user's alone: the server
        # unpickles what it finds there
        path = os.path.join(tempfile.gettempdir(), f"bench-preload-{secrets.token_hex(8)}",
                            "runs.pkl")
        # the server removes it once read; if it never reads it, this process does
        atexit.register(_remove, path)
        # a config refused before its runs were named: the server, still in its imports,
        # held the terminal's pipes 0.9 s after this process's one-line error (`bench run
        # bad.toml --jobs 2 | cat` took 1.6 s, against 0.65 s with --jobs 1)
        atexit.register(_stop_if_waiting)
        # this process's id: the server waits for the file while it lives (it may end
        # before the server's imports do, a config refused at once)
        os.environ[ENV] = f"{os.getpid()}:{path}"
        _PRELOAD_PATH = path
    try:
        _context(pool=False)
    finally:
        os.environ.pop(ENV, None)


#: The file the fork server waits for (:func:`preload_loops`), until it is written.
_PRELOAD_PATH: str | None = None


def preload_loops(configs: Sequence = ()) -> None:
    """Name the runs of ``configs`` to the fork server, which loads their cached loops.

    One run of each kind (:func:`bench.experiments.pool._kinds`): the server loads those
    whose loop is in the disk cache, once, before it forks any worker, so that no worker
    loads it again (a worker's first run started 0.3-0.4 s later when it loaded its loop
    itself, in every pool).
    The kinds are those of each config's own runs (:func:`~bench.experiments.plan.plan`,
    its controllers at its levels: a sweep's points share them, and are not planned twice).
    Called before the configs are checked: a config whose runs cannot be planned names
    none (the check says why). Nothing to name (or no server waiting): the server goes on
    at once. Written once. A file that cannot be written (a full disk, a cleaner that
    removed the folder) stops the waiting server; the first pool starts another.
    """
    global _PRELOAD_PATH, _ANSWER
    path, _PRELOAD_PATH = _PRELOAD_PATH, None
    if path is None:
        return
    import pickle

    from bench.experiments.plan import plan
    from bench.experiments.pool import _kinds

    try:
        kinds = _kinds([(c, s) for c in configs for s in plan(c)])
        blob = pickle.dumps(list(kinds.values()))
    except Exception:  # noqa: BLE001 - not checked yet, or a plugin's run that does not
        kinds, blob = {}, pickle.dumps([])  # pickle: no preload
    tmp = f"{path}.tmp"
    try:
        os.mkdir(os.path.dirname(path), 0o700)  # not there before: else it is not ours
    except OSError:
        _stop_waiting_server()
        return
    try:
        with open(tmp, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)  # whole or not there: the server waits for the name
    except OSError:
        _remove(tmp)  # and the folder: the file was not moved into place
        _stop_waiting_server()
        return
    if kinds:  # the server says which of them it found in the disk cache
        from multiprocessing import forkserver

        _ANSWER = (os.path.join(os.path.dirname(path), ANSWER), list(kinds),
                   getattr(forkserver._forkserver, "_forkserver_pid", None))


#: The fork server's answer to :func:`preload_loops` while it is not read: ``(path, kinds,
#: the server's pid)``. Read, it goes into :data:`_SERVER_CACHED`.
_ANSWER: tuple | None = None
#: Whether the fork server found each kind's loop in the disk cache (its answer).
_SERVER_CACHED: dict = {}
#: The longest wait for the server's answer [s] (it answers once its imports are done, as
#: the first pool waits for them anyway); none comes if it died or its folder went.
ANSWER_WAIT_S = 30.0


def _take_answer() -> None:
    """Read the fork server's answer (see :data:`_ANSWER`), waiting for it; then remove it.

    Only the answer, and the folder if that leaves it empty: with no answer (the server
    stalled past :data:`ANSWER_WAIT_S`, or died), the file the server is to read stays
    for it (removing it kept a stalled server waiting 600 s once it woke, and the pool with
    it); this process's exit, or the server's, removes the folder.
    """
    import pickle

    global _ANSWER
    if _ANSWER is None:
        return
    (path, kinds, pid), _ANSWER = _ANSWER, None
    t0 = time.monotonic()
    while not os.path.exists(path) and os.path.isdir(os.path.dirname(path)) and \
            _alive(pid) and time.monotonic() - t0 < ANSWER_WAIT_S:
        time.sleep(0.002)
    try:
        with open(path, "rb") as f:
            said = pickle.load(f)
    except Exception:  # noqa: BLE001 - no answer (or not whole): this process looks
        return
    if isinstance(said, list) and len(said) == len(kinds):
        _SERVER_CACHED.update(zip(kinds, (x is True for x in said)))
    for gone in (os.unlink, lambda p: os.rmdir(os.path.dirname(p))):
        try:
            gone(path)
        except OSError:
            pass


def _alive(pid) -> bool:
    """Whether process ``pid`` runs (not ended, nor a zombie not reaped yet)."""
    if not isinstance(pid, int):
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        try:
            os.kill(pid, 0)
        except OSError:
            return False
        return True


def _stop_if_waiting() -> None:
    """At exit: stop the fork server if it still waits for runs this process never named."""
    if _PRELOAD_PATH is not None:
        _stop_waiting_server()


def _stop_waiting_server() -> None:
    """Stop the fork server waiting for a file that will not come (:func:`preload_loops`).

    It has forked nothing yet; the next pool starts a new one, without the preload.
    """
    import signal
    from multiprocessing import forkserver

    server = forkserver._forkserver
    pid = getattr(server, "_forkserver_pid", None)
    if pid is None:
        return
    try:
        os.kill(pid, signal.SIGKILL)
        server._stop()  # reaps it and forgets it (multiprocessing's own, used by its tests)
    except Exception:  # noqa: BLE001 - another Python: the server ends its wait by itself
        pass


def _remove(path: str) -> None:
    """Remove a preload file (:func:`preload_loops`) and its folder, if they are still there.

    Only a folder named as bench names them (``bench-preload-*``), with the files bench
    writes in it (the server's answer too, :data:`ANSWER`).
    """
    folder = os.path.dirname(path)
    if not os.path.basename(folder).startswith("bench-preload-"):
        return
    names = (os.path.basename(path), "runs.pkl", "runs.pkl.tmp", ANSWER, f"{ANSWER}.tmp")
    for gone in [*(os.path.join(folder, n) for n in names), None]:
        try:
            os.unlink(gone) if gone is not None else os.rmdir(folder)
        except OSError:
            pass


def _ensure_forkserver() -> None:
    """Start the fork server (if it is not running), deaf to Ctrl-C.

    It imports :data:`PRELOAD` for a second or two, in this process group: a Ctrl-C then
    printed its ``KeyboardInterrupt`` traceback under bench's one-line message. Started with
    SIGINT ignored (kept across its ``exec``), it leaves Ctrl-C to this process, which stops
    the workers itself.
    """
    import signal
    import threading
    from multiprocessing import forkserver

    if threading.current_thread() is not threading.main_thread():
        forkserver.ensure_running()
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, old)
