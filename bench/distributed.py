"""Runs on a Dask distributed cluster (``bench run --scheduler ADDRESS``).

Imported only when a scheduler address is given, so that nothing of Dask is loaded
otherwise; ``dask`` and ``distributed`` come with the ``dask`` extra
(``pip install "bench[dask]"``). Each run is one task running
:func:`bench.experiments.run_one` on a worker: the workers need the same ``bench``
installed, and BLAS is pinned to one thread on each of them, as in local processes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from bench.errors import BenchError


def run_on_cluster(jobs_list: Sequence, address: str, progress: Callable | None = None,
                   record_qp: bool = False) -> list:
    """Run ``(config, spec)`` pairs as tasks on the cluster at ``address``; keep the order."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise BenchError("--scheduler: needs dask and distributed "
                         "(pip install \"bench[dask]\")") from None
    from bench.experiments import _pin_blas_threads, lost_run, run_one

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise BenchError(f"--scheduler: expected the address of a running Dask scheduler, "
                         f"could not connect to {address!r} ({exc})") from None
    try:
        client.run(_pin_blas_threads)
        futures = {client.submit(run_one, cfg, spec, record_qp, pure=False): i
                   for i, (cfg, spec) in enumerate(jobs_list)}
        results = [None] * len(jobs_list)
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                results[i] = fut.result()
            except Exception as exc:  # the task could not run there: that run fails alone
                results[i] = lost_run(*jobs_list[i], f"the Dask worker failed "
                                      f"({type(exc).__name__}: {exc})")
            if progress is not None:
                progress(jobs_list[i][1], results[i])
        return results
    finally:
        client.close()
