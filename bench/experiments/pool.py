"""Running many runs: in this process, in a pool of worker processes, or on a Dask cluster.

:func:`run_many` hands runs to worker processes (forked from a fork server that imported
bench once, :func:`start_workers_early`) in tasks of several runs (:func:`_chunks`); a run
a worker cannot take, or whose worker dies, is a ``failed`` run with the reason, and the
others go on. :func:`warm` compiles, or loads from the disk cache, the compiled loop of
each kind of run before the runs start, in the pool's workers when there are several.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from bench import engine, forkserver
from bench.config import ExperimentConfig
from bench.controllers import CONTROLLERS
from bench.experiments.plan import RunResult, RunSpec, build_controller, plan
from bench.experiments.runs import lost_run, model_of, run_one
from bench.forkserver import (  # noqa: F401 - the pools' context, named here too
    PRELOAD,
    START_METHOD,
    _context,
    _remove,
    preload_loops,
    start_workers_early,
)
from bench.simulate import intervals


def _pin_blas_threads() -> None:
    """Limit every BLAS library loaded in this process to one thread.

    The matrices here are at most 20 x 20; extra BLAS threads only spin, and with
    several processes they fight over the cores (a 2-core run of 20 runs took four
    times longer with the default two OpenBLAS threads per process).
    """
    from threadpoolctl import threadpool_limits

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    threadpool_limits(1)


def run_many(jobs_list: Sequence[tuple[ExperimentConfig, RunSpec]], jobs: int = 1,
             progress: Callable[[RunSpec, RunResult], None] | None = None,
             record_qp: bool = False, scheduler: str | None = None,
             trajectories: bool = True,
             saves: Sequence[tuple] | None = None) -> list[RunResult]:
    """Run ``(config, spec)`` pairs, in ``jobs`` processes when ``jobs > 1``.

    Without ``trajectories`` the worker processes send back the rows only (a run's
    trajectory pickles to 150 kB a thousand samples, and passing it cost a sweep of
    short runs more than running them); a run in this process keeps its own.

    ``saves`` (one ``(folder, figures)`` a run, as :func:`~bench.experiments.folders.
    _save_run` takes them): in a pool, each worker saves the runs it ran there itself
    (``saved``; their curves are in their files). Saving in this process took it 3 ms a run
    of 30 s, CPU the two workers of a 2-core machine wanted. A run whose worker could not
    save it comes back whole, for this process to save (and say why it cannot).

    With ``scheduler`` (a Dask scheduler address, or a client of one from
    :func:`bench.distributed.connect`) the runs go to that Dask cluster
    instead, and ``jobs`` is ignored. ``progress(spec, result)`` is called in this
    process as each run finishes. Results come back in the order of ``jobs_list``
    whatever order the runs finish in.
    """
    _pin_blas_threads()
    if scheduler is not None:
        from bench.distributed import run_on_cluster

        return run_on_cluster(jobs_list, scheduler, progress, record_qp)
    if jobs <= 1 or len(jobs_list) <= 1:
        out = []
        for cfg, spec in jobs_list:
            res = run_one(cfg, spec, record_qp)
            out.append(res)
            if progress is not None:
                progress(spec, res)
        return out
    warm(jobs_list, record_qp, jobs)
    return _run_pool(jobs_list, jobs, progress, record_qp, trajectories, saves)


def warm(jobs_list: Sequence[tuple[ExperimentConfig, RunSpec]], record_qp: bool = False,
         jobs: int = 1) -> float:
    """Compile the loop of each distinct kind of compiled run once, before a pool starts.

    A kind is a plant, a controller and its hold; the workers then load the loops from the
    disk cache (:mod:`bench.engine.build`) instead of each compiling them again. A kind
    that fails to compile is left to its runs, which record the failure as their status.
    With ``jobs > 1`` the kinds not in the cache yet are compiled in up to ``jobs``
    processes at once, a controller's in one (:func:`_compile_in_pool`; a cold ``bench
    compare`` has 16 kinds of 6-25 s each), and the parent loads none (its workers do);
    with one job they are compiled, or loaded, here, for this process's runs. Returns the
    seconds spent.
    """
    t0 = time.perf_counter()
    if record_qp:  # recorded runs take the Python engine
        return 0.0
    kinds = _kinds(jobs_list)
    todo = list(kinds.values())
    if jobs > 1:  # the workers load the cached loops; the others are compiled
        # a kind tried before in this process is not tried again: a loop numba will not
        # cache (NUMBA_OPT=0: "dynamic globals") would be compiled once more for nothing
        todo = [pair for kind, pair in kinds.items()
                if kind not in _WARMED and not _is_cached(kind, pair)]
        _WARMED.update(kinds)
        names = {spec.controller.name for _, spec in todo}
        if len(names) > 1:  # else this process compiles them as well as several would
            lost = _compile_in_pool(todo, min(jobs, len(names)))
            # the pairs of a worker that died (and of those its pool took down with it)
            # are compiled here, unless they reached the cache before
            todo = [pair for pair in lost if not _cached(*pair)]
    for cfg, spec in todo:
        _compile_pair(cfg, spec)
    return time.perf_counter() - t0


def _kinds(jobs_list) -> dict:
    """Return one ``(config, spec)`` of each kind of compiled run in ``jobs_list``, by kind.

    A kind is a plant, a controller, its hold, the engine setting and whether bounds act.
    """
    kinds = {}
    for cfg, spec in jobs_list:
        kind = (cfg.plant, spec.controller.name, cfg.fl_hold, cfg.engine, spec.bounds.active)
        if kind not in kinds and cfg.engine != "python" and not cfg.refused:
            kinds[kind] = (cfg, spec)
    return kinds


def uncached(jobs_list: Sequence[tuple[ExperimentConfig, RunSpec]]) -> int:
    """Return how many kinds of compiled run (see :func:`warm`) are not in the disk cache."""
    kinds = _kinds(jobs_list)
    return sum(not _is_cached(kind, pair) for kind, pair in kinds.items())


def _is_cached(kind, pair) -> bool:
    """Whether the loop of this kind of run is in the disk cache: the server's word, if any.

    The fork server that :func:`~bench.forkserver.preload_loops` named the runs to looks
    before it loads them, with numba imported (:func:`~bench.forkserver._take_answer`);
    asked here, the look imported numba and the loops' modules in this process (0.2 s of
    a sweep's 3), which runs nothing compiled.
    """
    forkserver._take_answer()
    said = forkserver._SERVER_CACHED.get(kind)
    return _cached(*pair) if said is None else said


def _compile_pair(cfg: ExperimentConfig, spec: RunSpec) -> None:
    """Compile (or load) the loop of one run; a failure is left to the run, which says it."""
    try:
        engine.compile_only(cfg.make_plant(), build_controller(spec.controller), spec.bounds,
                            cfg.reference, cfg.dt, cfg.fl_hold, model_of(cfg))
    except Exception:  # noqa: BLE001 - the run itself says what went wrong
        pass


#: The kinds (see :func:`warm`) whose loops this process has had compiled for a pool.
_WARMED: set = set()


def _cached(cfg: ExperimentConfig, spec: RunSpec) -> bool:
    """Whether the compiled loop of this run is in the disk cache.

    No compiled form: yes, there is nothing to compile; a build that fails: yes, the run
    says why.
    """
    try:
        return engine.is_cached(cfg.make_plant(), build_controller(spec.controller),
                                spec.bounds, cfg.reference, cfg.dt, cfg.fl_hold,
                                model_of(cfg))
    except Exception:  # noqa: BLE001 - NoCompiledForm, or a bad setting: the run says it
        return True


def _compile_some(blobs: list[bytes]) -> None:
    """Compile the loops of pickled ``(config, spec)`` pairs in a worker, in turn.

    See :func:`warm`.
    """
    import pickle

    for blob in blobs:
        _compile_pair(*pickle.loads(blob))


#: Rough compile cost of a controller's loop, against MPC-FL's (measured cold: MPC-TSF's
#: 20-25 s on the joint, SDRE's 9, MPC-FL's 6-10), to hand out the longest first.
_COMPILE_COST = {"mpc_tsf": 3.0, "sdre": 1.3}


def _compile_in_pool(pairs, workers: int) -> list:
    """Compile the loops of ``pairs`` in a pool of ``workers`` processes, into the disk cache.

    One task per controller, its loops one after the other in one worker: the loops of a
    controller share its kernels, which a worker compiles once (two workers on the two
    MPC-TSF loops of the arm each took 50 s, against 22 s for one of them alone). The
    costliest first. A pair that does not pickle is left to its run (which says why).
    Returns the pairs of the tasks that did not finish (a worker died: the pool takes the
    others down with it).
    """
    import pickle
    from concurrent.futures import wait

    groups: dict[str, list] = {}
    for cfg, spec in pairs:
        try:
            blob = pickle.dumps((cfg, spec))
        except Exception:  # noqa: BLE001 - its run goes to a worker no better: said there
            continue
        groups.setdefault(spec.controller.name, []).append(((cfg, spec), blob))
    tasks = sorted(groups.values(), key=lambda g: -_COMPILE_COST.get(
        g[0][0][1].controller.name, 1.0) * len(g))
    ctx = _context()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_start_worker,
                               initargs=(os.getpid(), _registry_blob()))
    try:
        futures = {pool.submit(_compile_some, [b for _, b in g]): g for g in tasks}
        pending = set(futures)
        while pending:  # bounded waits: Ctrl-C is taken at once
            _, pending = wait(pending, timeout=1.0)
    except BaseException:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    lost = []
    for fut, g in futures.items():
        if fut.cancelled() or fut.exception() is not None:
            lost += [pair for pair, _ in g]
    return lost


def _stop_pool(pool) -> None:
    """Stop a pool's workers now (Ctrl-C, or a crash in this process), runs under way too."""
    procs = list(getattr(pool, "_processes", {}).values())
    for proc in procs:
        proc.terminate()  # a shutdown that waits would wait for their runs
    for proc in procs:
        proc.join(5.0)
    # A worker killed while it sent a result leaves half a message in the result pipe, and
    # the pool's thread waited for the rest forever (1 Ctrl-C in 3 here). This process
    # holds the pipe's last write end: closed, the read ends (EOF), the pool finds itself
    # broken, and its thread ends.
    writer = getattr(getattr(pool, "_result_queue", None), "_writer", None)
    if writer is not None:
        try:
            writer.close()
        except OSError:
            pass



def map_in_workers(fn: Callable, calls: Sequence[tuple], jobs: int,
                   done: Callable[[int, object], None] | None = None) -> list:
    """Return ``[fn(*args) for args in calls]``, computed in up to ``jobs`` worker processes.

    For work that splits into independent pieces (``bench robust``'s figures, a sweep's
    check). A call that could not be made there (arguments that do not pickle, a worker
    that died, an error in ``fn``) is made in this process instead, so that it raises here
    as it would without workers. ``done(k, result)`` is called here as each call's result
    is taken, in the order of ``calls``; when it returns true the rest are not waited for
    (the workers are stopped) and the results so far are returned.
    """
    if jobs <= 1 or len(calls) <= 1:
        out = []
        for k, args in enumerate(calls):
            out.append(fn(*args))
            if done is not None and done(k, out[-1]):
                break
        return out
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(calls)), mp_context=_context(),
                               initializer=_start_worker,
                               initargs=(os.getpid(), _registry_blob()))
    try:
        futures = [pool.submit(fn, *args) for args in calls]
        out = []
        for k, (fut, args) in enumerate(zip(futures, calls)):
            try:
                out.append(fut.result())
            except Exception:  # noqa: BLE001 - made again here, where it says what is wrong
                out.append(fn(*args))
            if done is not None and done(k, out[-1]):
                _stop_pool(pool)  # the rest are not wanted
                break
        return out
    except BaseException:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


#: What a worker process found wrong when it started (see :func:`_start_worker`).
_WORKER_ERROR: list[str] = []


def _run_pool(jobs_list, jobs, progress, record_qp, trajectories=True,
              saves=None) -> list[RunResult]:
    """:func:`run_many` in a pool of ``jobs`` worker processes.

    A run that cannot go to a worker (its config does not pickle), that a worker cannot
    take (it cannot import what the run needs), or whose worker dies, is recorded as failed,
    with a status saying why (``lost``: not saved, so that ``--resume`` runs it again), and
    the other runs go on.
    """
    import pickle
    from concurrent.futures import FIRST_COMPLETED, wait

    results: list[RunResult | None] = [None] * len(jobs_list)

    def lose(i, why):
        results[i] = lost_run(*jobs_list[i], why)
        if progress is not None:
            progress(jobs_list[i][1], results[i])

    blobs = {}
    for i, (cfg, spec) in enumerate(jobs_list):
        try:
            blobs[i] = pickle.dumps((cfg, spec, saves[i] if saves else None))
        except Exception as exc:  # e.g. a plant class defined inside a function
            lose(i, f"cannot send the run to a worker process ({type(exc).__name__}: {exc}); "
                    "define the plant at the top level of an importable module, or use "
                    "--jobs 1")
    ctx = _context()
    from bench import memo

    # the workers start with what the parent computed (the check built every controller)
    init = (os.getpid(), _registry_blob(), memo.snapshot())

    def one_pool(indices, workers):
        """Run ``indices`` in one pool; return those whose pool broke under them."""
        broken = []
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_start_worker, initargs=init)
        try:
            futures = {pool.submit(_run_chunk_in_worker, [blobs[i] for i in chunk], record_qp,
                                   trajectories): chunk
                       for chunk in _chunks(indices, jobs_list, workers)}
            pending = set(futures)
            while pending:
                # bounded waits: a pool whose worker died is found broken within a second
                ready, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
                for fut in ready:
                    chunk = futures[fut]
                    try:
                        got = fut.result()
                    except BrokenProcessPool:
                        broken += chunk
                        continue
                    except Exception as exc:  # e.g. a result that does not pickle
                        got = [f"the worker process failed ({type(exc).__name__}: {exc})"] \
                            * len(chunk)
                    for i, one in zip(chunk, got):
                        if isinstance(one, str):
                            lose(i, one)
                            continue
                        results[i] = one
                        if progress is not None:
                            progress(jobs_list[i][1], results[i])
        except BaseException:  # Ctrl-C, or a crash here: the runs under way stop now
            _stop_pool(pool)
            raise
        finally:
            # after terminate, the wait is short, and lets the pool's thread end before the
            # interpreter does (else "Exception ignored ... Bad file descriptor" on stderr)
            pool.shutdown(wait=True, cancel_futures=True)
        return broken

    # a worker that died took the pool's other runs with it: those go again, in a new pool
    # of as many workers (a worker killed from outside: the rest runs at full speed), and
    # what breaks that one too goes again each alone, so that only the run that kills its
    # worker is lost
    broken = one_pool(sorted(blobs), jobs)
    if broken and jobs > 1:
        broken = one_pool(broken, jobs)
    for i in broken:
        for j in one_pool([i], 1):
            lose(j, "its worker process died (killed, out of memory, or a crash in native "
                    "code)")
    return results


#: Most runs in one task of a pool (see :func:`_chunks`).
CHUNK_RUNS = 16


def _chunks(indices: list[int], jobs_list, workers: int) -> list[list[int]]:
    """Group consecutive runs into the tasks of a pool: each about 1/8 of a worker's share.

    A task costs the parent a pickle, a message and a future whatever its size: the 504
    short runs of ``configs/sweep_flexjoint_mpcfl.toml`` sent one a task spent more in
    that than in running them. The work of a run is counted as its RK4 sub-steps at
    ``max_step`` (:mod:`bench.workload`); a task holds at most :data:`CHUNK_RUNS` runs, and a
    run of more work than a task's share goes alone, so that long runs still spread over
    the workers. A worker that dies takes its task's runs with it; :func:`_run_pool` runs
    those again (in a new pool, then what breaks that one too one run a pool).
    """
    from bench.integrate import substeps

    def work(i):
        cfg = jobs_list[i][0]
        return intervals(cfg.t_final, cfg.dt) * substeps(cfg.dt, cfg.max_step)

    share = sum(work(i) for i in indices) / max(1, 8 * workers)
    out, chunk, held = [], [], 0.0
    for i in indices:
        w = work(i)
        if chunk and (held + w > share or len(chunk) == CHUNK_RUNS):
            out.append(chunk)
            chunk, held = [], 0.0
        chunk.append(i)
        held += w
    return out + [chunk] * bool(chunk)


def _registry_blob() -> bytes:
    """Return the plants and controllers registered in this process, pickled (by name)."""
    import pickle

    from bench.plants import PLANTS

    out = {}
    for name, registry in (("PLANTS", PLANTS), ("CONTROLLERS", CONTROLLERS)):
        for k, v in registry.items():
            try:
                out[(name, k)] = pickle.dumps(v)
            except Exception:  # not picklable: the worker will say so if a run needs it
                pass
    return pickle.dumps(out)


def _start_worker(parent: int, registry: bytes, memos: bytes = b"") -> None:
    """Set up a worker process: one BLAS thread, the parent's registrations, its death.

    It starts with the parent's memo tables (:mod:`bench.memo`). Stopped by the parent
    (SIGTERM), it removes the temporary file of a run it was saving, and exits.

    It ignores SIGINT, which the terminal sends to the parent and the workers alike: the
    parent stops the workers itself (:func:`_run_pool`).

    The worker dies with its parent: on Linux by ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, and
    anywhere by a watchdog thread that ends the process once the parent is gone. Nothing
    here raises: what goes wrong is kept for :func:`_run_in_worker` to report.
    """
    import pickle
    import signal
    import threading

    ppid = os.getppid()
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # not Linux
        pass

    from bench.forkserver import _alive as alive  # a zombie parent (killed, not reaped) too:
    # the workers held the fork server's pipe, and a caller reading bench's output to its
    # end waited for ever

    def watch():
        while os.getppid() == ppid and alive(parent):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="bench-parent-watch").start()

    def stopped(signum, frame):  # the parent stops the pool (Ctrl-C): no half-written file
        from bench.results import WRITING

        for tmp in list(WRITING):
            try:
                tmp.unlink()
            except OSError:
                pass
        os._exit(128 + signum)

    signal.signal(signal.SIGTERM, stopped)
    # Ctrl-C reaches the whole process group; the parent decides (it stops the workers and
    # saves what finished): a worker interrupted between two runs could hang the pool
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _pin_blas_threads()
    except Exception as exc:
        _WORKER_ERROR.append(f"pinning BLAS threads: {type(exc).__name__}: {exc}")
    from bench.plants import PLANTS

    registries = {"PLANTS": PLANTS, "CONTROLLERS": CONTROLLERS}
    try:
        entries = pickle.loads(registry)
    except Exception as exc:
        entries = {}
        _WORKER_ERROR.append(f"{type(exc).__name__}: {exc}")
    from bench import registry as names

    for (name, key), blob in entries.items():
        try:
            if key in registries[name]:  # bench's own
                registries[name][key] = pickle.loads(blob)
            else:  # a plugin the parent found: found here too (its code in run keys)
                names.adopt("plant" if name == "PLANTS" else "controller", key,
                            pickle.loads(blob))
        except Exception as exc:  # a module that only the parent can import
            _WORKER_ERROR.append(f"{name[:-1].lower()} {key!r}: {type(exc).__name__}: {exc}")
    if memos:
        from bench import memo

        try:
            memo.seed(memos)
        except Exception:  # noqa: BLE001 - a cache: without it the runs compute the same
            pass


def _run_chunk_in_worker(blobs: list[bytes], record_qp: bool, trajectory: bool = True
                         ) -> list[RunResult | str]:
    """Run the pickled runs of one task in turn (:func:`_run_in_worker` each)."""
    return [_run_in_worker(b, record_qp, trajectory) for b in blobs]


def _run_in_worker(blob: bytes, record_qp: bool, trajectory: bool = True) -> RunResult | str:
    """Run one pickled ``(config, spec, save)`` in a worker; a string says why it could not.

    Without ``trajectory`` the result goes back without it (its rows say all the rest);
    with ``save`` (``(folder, figures)``), the run is saved there first (``saved``).
    """
    import pickle

    try:
        cfg, spec, save = pickle.loads(blob)
        plant = cfg.make_plant()
        build_controller(spec.controller)
    except Exception as exc:
        why = f"{type(exc).__name__}: {exc}"
        if _WORKER_ERROR:
            why += f"; on start-up: {'; '.join(_WORKER_ERROR)}"
        return (f"the worker process could not load what the run needs ({why}); make the "
                "module that defines it importable, or use --jobs 1")
    res = run_one(cfg, spec, record_qp)
    if save is not None:
        from bench.experiments.folders import _save_run

        try:
            _save_run(save[0], cfg, res, plant, save[1])
            res.saved = True
        except Exception:  # noqa: BLE001 - the parent saves it, and says what went wrong
            return res
    if not trajectory:
        res.trajectory = None
    return res


def run_experiment(cfg: ExperimentConfig,
                   progress: Callable[[RunSpec, RunResult], None] | None = None,
                   jobs: int = 1, record_qp: bool = False) -> list[RunResult]:
    """Run the whole sweep, calling ``progress`` after each run."""
    return run_many([(cfg, spec) for spec in plan(cfg)], jobs, progress, record_qp)
