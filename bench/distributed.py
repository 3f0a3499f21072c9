"""Runs on a Dask distributed cluster (``bench run --scheduler ADDRESS``).

Imported only when a scheduler address is given, so that nothing of Dask is loaded
otherwise; ``dask`` and ``distributed`` come with the ``dask`` extra
(``pip install "bench[dask]"``). Each run is one task running
:func:`bench.experiments.run_one` on a worker: the workers need the same ``bench``
installed, and BLAS is pinned to one thread on each of them, as in local processes.

Nothing waits forever: a scheduler with no worker is an error after
:data:`WORKER_WAIT_S` (``BENCH_WORKER_WAIT_S`` in the environment overrides it), and so
is a cluster that loses all its workers mid-run for as long; the runs finished by then
are saved (``bench run --resume`` does the rest).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence

from bench.errors import BenchError

#: How long to wait for a worker [s], at the start and when all are gone mid-run.
WORKER_WAIT_S = 30.0


def worker_wait() -> float:
    """Return the wait for a worker [s]: ``BENCH_WORKER_WAIT_S`` if set, else the default."""
    try:
        return float(os.environ.get("BENCH_WORKER_WAIT_S", WORKER_WAIT_S))
    except ValueError:
        return WORKER_WAIT_S


def connect(address: str):
    """Return a Dask client of the scheduler at ``address`` that has a worker.

    Called before anything is written, so that a wrong address or a cluster without workers
    leaves no output folder behind.

    Raises
    ------
    BenchError
        Without dask installed, when nothing answers at ``address``, or when no worker
        joins within :func:`worker_wait` seconds.
    """
    try:
        from dask.distributed import Client
    except ImportError:
        raise BenchError("--scheduler: needs dask and distributed "
                         "(pip install \"bench[dask]\")") from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise BenchError(f"--scheduler: expected the address of a running Dask scheduler, "
                         f"could not connect to {address!r} ({exc})") from None
    patience = worker_wait()
    try:
        client.wait_for_workers(n_workers=1, timeout=patience)
    except TimeoutError:
        client.close()
        raise BenchError(f"--scheduler: the Dask scheduler at {address} has no workers "
                         f"(waited {patience:g} s); start some with dask worker "
                         f"{address}") from None
    return client


def run_on_cluster(jobs_list: Sequence, address, progress: Callable | None = None,
                   record_qp: bool = False) -> list:
    """Run ``(config, spec)`` pairs as tasks on a Dask cluster; keep the order.

    ``address`` is the scheduler's address or a client from :func:`connect`, which this
    closes when done.
    """
    from dask.distributed import wait

    from bench.experiments import lost_run, run_one
    from bench.experiments.pool import _pin_blas_threads

    client = connect(address) if isinstance(address, str) else address
    address = client.scheduler.address
    patience = worker_wait()
    try:
        client.run(_pin_blas_threads)
        futures = {client.submit(run_one, cfg, spec, record_qp, pure=False): i
                   for i, (cfg, spec) in enumerate(jobs_list)}
        results = [None] * len(jobs_list)
        pending, alone_since = set(futures), None
        while pending:
            try:
                done, pending = wait(pending, timeout=1.0, return_when="FIRST_COMPLETED")
            except TimeoutError:  # nothing finished within the second
                done = set()
            got = 0
            for fut in done:
                i = futures[fut]
                try:
                    results[i] = fut.result(timeout=patience)
                except TimeoutError:  # finished, but on a worker that has gone since: the
                    # scheduler runs it again if a worker is left (a wait without a timeout
                    # here waited forever when none was)
                    pending.add(fut)
                    continue
                except Exception as exc:  # the task could not run there (KilledWorker, an
                    # import that fails on the worker): that run fails alone
                    results[i] = lost_run(*jobs_list[i], f"the Dask worker failed "
                                          f"({type(exc).__name__}: {exc})")
                got += 1
                if progress is not None:
                    progress(jobs_list[i][1], results[i])
            if got or not pending:
                alone_since = None
            elif client.nthreads():
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > patience:
                raise BenchError(f"--scheduler: the Dask cluster at {address} lost all its "
                                 f"workers (none for {patience:g} s), {len(pending)} run(s) "
                                 f"not finished; {_saved(results)}")
        return results
    finally:
        client.close()


def _saved(results: list) -> str:
    """Say how many runs finished (and were saved), for a message."""
    n = sum(r is not None for r in results)
    return f"{n} of {len(results)} runs finished and saved (--resume does the rest)"
