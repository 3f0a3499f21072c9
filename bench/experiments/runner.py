"""The one sweep runner: several configs' runs in one pool, each saved in its own folder.

:func:`run_sweeps` is what ``bench run``, ``bench robust`` and ``bench compare`` go
through; :func:`run_sweep` is it for one config.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from bench.config import ExperimentConfig
from bench.errors import BenchError, ConfigError
from bench.experiments.folders import (
    RUNS_DIR,
    STAMP,
    WRITTEN_DIRS,
    _clean_partials,
    _load_run,
    _planned_files,
    _recorded_files,
    _remove_recorded,
    _save_run,
    guard_output,
    lock_output,
)
from bench.experiments.outputs import write_outputs
from bench.experiments.plan import RunResult, RunSpec, config_hash, plan_runs
from bench.experiments.pool import run_many


def run_sweep(cfg: ExperimentConfig, out: Path | None = None, jobs: int = 1,
              scheduler: str | None = None, resume: bool = False, overwrite: bool = False,
              progress: Callable[[RunSpec, RunResult], None] | None = None,
              record_qp: bool = False, curves: bool = False
              ) -> tuple[list[RunResult], dict[str, Path]]:
    """Run every run of ``cfg`` (sweep points included) and write all its results.

    ``scheduler`` is a Dask scheduler's address, or a client of one from
    :func:`bench.distributed.connect` (``bench run`` connects before it prints anything).

    Each finished run is saved at once under ``<out>/runs/<key>.json`` (and its time
    series), atomically; ``metrics.csv`` is assembled from all runs at the end, in plan
    order, so that it does not depend on which process finished first. With ``resume``
    the runs that already have a saved result are not run again.

    One writer at a time: the folder's lock (:func:`lock_output`) is held throughout, and
    the stamp (``sweep.json``) lists the files bench writes there, which are all that
    ``overwrite`` removes.

    With ``curves`` every run's curves are kept (``runs/<key>.curves.npz`` when the config
    writes no time series, and the trajectories in the results), as for a figure, sweep
    points too: ``bench robust`` draws its envelopes from them.

    Raises
    ------
    BenchError
        When another bench process is writing in ``out``.
    """
    return run_sweeps([(cfg, Path(out or cfg.output))], jobs, scheduler, resume, overwrite,
                      progress, record_qp, curves)[0]


def run_sweeps(work: Sequence[tuple[ExperimentConfig, Path]], jobs: int = 1,
               scheduler: str | None = None, resume: bool = False, overwrite: bool = False,
               progress: Callable[[RunSpec, RunResult], None] | None = None,
               record_qp: bool = False, curves: bool = False, code: str | None = None,
               outputs: bool = True, left: Callable[[int], None] | None = None,
               trajectories: bool = False
               ) -> list[tuple[list[RunResult], dict[str, Path]]]:
    """:func:`run_sweep` of several ``(config, output folder)`` at once: the one sweep runner.

    Every study goes through it: ``bench run`` (one config), ``bench robust`` (each
    perturbation's draws and nominal run) and ``bench compare`` (the paper's cases). All
    their runs go to one pool (or cluster), the costliest first (:func:`_cost`), so that
    the workers finish together and start once; each run is saved in its own config's
    folder as it finishes, and each folder gets its files at the end. Returns
    ``(results, files written)`` per config, in ``work`` order.

    ``code`` (a :func:`bench.registry.runs_code_key`): with ``resume``, a saved run is
    reused only if this code made it, under the same ``experiment.engine`` setting
    (``bench compare``'s reuse; ``--resume`` trusts the run key alone). Without
    ``outputs`` no ``metrics.csv``, metadata or figures are written (the caller makes
    its own from the results; the runs are saved all the same). ``left(n)`` is called
    with the number of runs to run (those not resumed) before the first starts. With
    ``trajectories`` every run that ran keeps its whole trajectory in its result (``bench
    compare``'s checks read them); without, a worker's run comes back without it (its
    files hold what a figure needs).
    """
    from contextlib import ExitStack

    work = [(cfg, Path(out)) for cfg, out in work]
    plans = []
    for cfg, out in work:
        pairs = plan_runs(cfg)
        chash = config_hash(cfg, pairs)
        guard_output(cfg, out, resume, overwrite, chash)
        for sub in WRITTEN_DIRS:  # found before a run, not after the first one
            if (out / sub).exists() and not (out / sub).is_dir():
                raise ConfigError(cfg.source, "experiment.output", f"a folder whose {sub} "
                                  "is a folder bench can write in (it is a file)",
                                  str(out / sub))
            if (out / sub).is_dir() and not os.access(out / sub, os.W_OK):
                raise ConfigError(cfg.source, "experiment.output", f"a folder whose {sub}/ "
                                  "can be written (read-only, or not this user's)",
                                  str(out / sub))
        plans.append((pairs, chash))
    client = scheduler
    if isinstance(scheduler, str):  # before anything is written: a wrong address leaves nothing
        from bench.distributed import connect

        client = connect(scheduler)
    try:
        with ExitStack() as locks:
            for cfg, out in work:
                try:
                    out.mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise ConfigError(cfg.source, "experiment.output", "a folder that can be "
                                      "made", f"{out} ({exc.strerror})") from None
                # one writer at a time, until the runs are written
                locks.enter_context(lock_output(out, cfg))
            return _run_sweeps_locked(work, plans, jobs, client, resume, overwrite, progress,
                                      record_qp, curves, code, outputs, left, trajectories)
    finally:
        if client is not None:
            client.close()  # closed already when the runs went to it; closing twice is fine


#: A run's cost on each engine against the compiled one's, to order a pool's runs beside
#: each controller's :data:`bench.workload.STEP_COST` (the kernels interpreted: SDRE's step
#: 2 ms against 10 µs).
_ENGINE_COST = {"python": 50.0}


def _cost(cfg: ExperimentConfig, spec: RunSpec) -> float:
    """Return a rough cost of a run, to order a pool's runs (:func:`run_sweeps`)."""
    from bench.workload import STEP_COST

    return STEP_COST.get(spec.controller.name, 1.0) * cfg.t_final / cfg.dt * \
        _ENGINE_COST.get(cfg.engine, 1.0)


class _Folder:
    """One config's output folder in :func:`run_sweeps`: its stamp written, its saved runs."""

    def __init__(self, cfg, out, pairs, chash, resume, overwrite, record_qp, curves, code):
        import json

        from bench import results as res_io

        self.cfg, self.out, self.pairs = cfg, out, pairs
        try:
            old = json.loads((out / STAMP).read_text())
            old = old if isinstance(old, dict) else {}
        except (OSError, ValueError):
            old = {}
        recorded = _recorded_files(out, old) if (out / STAMP).exists() else []
        if overwrite and not resume and recorded:
            # the old results go (bench's own files, as the stamp lists them, and nothing
            # else): a new run must not pick up any of them
            _remove_recorded(out, recorded)
            recorded = []
        _clean_partials(out)
        self.new_stamp = not (out / STAMP).exists()
        files = list(dict.fromkeys(recorded + _planned_files(cfg, pairs, record_qp, curves)))
        stamp = {"config": chash, "source": str(cfg.source), "name": cfg.name, "files": files}
        if cfg.points:  # each point's values as the config gave them (an integer stays one)
            stamp["sweep"] = [dict(point) for point, _ in cfg.points]
        res_io.atomic_write(out / STAMP, lambda p: p.write_text(json.dumps(stamp) + "\n"))
        # names and sizes only: every sweep point has the same kind of plant
        self.plant = cfg.make_plant()
        self.figures = bool(cfg.plots and not cfg.points) or curves  # the runs' curves kept
        self.done = {}
        if resume:
            for c, spec in pairs:
                r = _load_run(out, c, spec, self.plant, self.figures, record_qp, code)
                if r is not None:
                    self.done[spec.key] = r

    def forget_stamp(self) -> None:
        """Nothing ran (e.g. no scheduler there): leave no new stamp behind."""
        if self.new_stamp and not any((self.out / RUNS_DIR).glob("*.json")):
            (self.out / STAMP).unlink(missing_ok=True)


def _run_sweeps_locked(work, plans, jobs, scheduler, resume, overwrite, progress, record_qp,
                       curves, code, outputs, left=None, trajectories=False):
    """:func:`run_sweeps` with the output folders made and their locks held."""
    import time as _time

    folders = [_Folder(cfg, out, pairs, chash, resume, overwrite, record_qp, curves, code)
               for (cfg, out), (pairs, chash) in zip(work, plans)]
    todo = sorted(((f, c, s) for f in folders for c, s in f.pairs if s.key not in f.done),
                  key=lambda t: -_cost(t[1], t[2]))
    owner = {id(s): (f, c) for f, c, s in todo}  # run_many hands back our spec
    if left is not None:
        left(len(todo))

    def finished(spec, res):
        f, c = owner[id(spec)]
        if not res.lost and not res.saved:
            _save_run(f.out, c, res, f.plant, f.figures)
        if progress is not None:
            progress(spec, res)

    t0 = _time.perf_counter()
    try:
        ran = run_many([(c, s) for _, c, s in todo], jobs, finished, record_qp, scheduler,
                       trajectories=trajectories,
                       saves=[(f.out, f.figures) for f, _, _ in todo])
    except BenchError:
        for f in folders:
            f.forget_stamp()
        raise
    finally:  # the workers are gone and the locks held: a temporary file left is a killed
        for f in folders:  # worker's (SIGKILL, which it cannot clean up after)
            _clean_partials(f.out)
    wall = _time.perf_counter() - t0
    new = {(id(f), s.key): r for (f, _, s), r in zip(todo, ran)}
    out = []
    for f in folders:
        results = [f.done.get(s.key) or new[id(f), s.key] for _, s in f.pairs]
        written = write_outputs(f.cfg, results, f.out, wall, timeseries=False) if outputs \
            else {}
        out.append((results, written))
    return out
