"""From a resolved config to a sweep of closed-loop runs, result rows and files.

A run is one controller at one constraint level (at one sweep point or draw). Runs are
independent; each builds its own plant and controller. A run that diverges, or whose
controller fails, is data: its rows carry the status and the sweep goes on.

One module a seam, each readable alone; imports flow down this list:

:mod:`~bench.experiments.plan`
    which runs a config makes (:class:`RunSpec`, run keys, :func:`plan_runs`) and the
    hash of their settings;
:mod:`~bench.experiments.runs`
    one run: the closed loop on the config's model and perturbations (:func:`run_one`),
    its metric rows and its status (``ok``, ``not tracking``, ``degraded``, ...);
:mod:`~bench.experiments.pool`
    running many: in this process, a pool of worker processes or a Dask cluster
    (:func:`run_many`), and the compiled loops warmed before (:func:`warm`);
:mod:`~bench.experiments.check`
    every controller built once before any run, so that a bad setting fails first;
:mod:`~bench.experiments.folders`
    the output folder: its guard against another config's results, its lock against a
    second writer, the per-run files that ``--resume`` reads back;
:mod:`~bench.experiments.outputs`
    the files of a finished sweep: ``metrics.csv``, its metadata, time series, figures;
:mod:`~bench.experiments.runner`
    the one sweep runner every study goes through (:func:`run_sweeps`).

The names below are the package's public ones; the modules' private helpers are imported
from their module.
"""

from bench.experiments.check import check
from bench.experiments.folders import (
    CURVES,
    RUNS_DIR,
    STAMP,
    check_unlocked,
    guard_output,
    lock_output,
)
from bench.experiments.outputs import write_outputs, write_qps
from bench.experiments.plan import (
    RunResult,
    RunSpec,
    build_controller,
    config_hash,
    figure_keys,
    plan,
    plan_runs,
    sweep_keys,
)
from bench.experiments.pool import (
    map_in_workers,
    preload_loops,
    run_experiment,
    run_many,
    start_workers_early,
    uncached,
    warm,
)
from bench.experiments.runner import run_sweep, run_sweeps
from bench.experiments.runs import (
    STATUS_RULES,
    STATUS_WORDS,
    lost_run,
    model_of,
    most_serious,
    perturbation_of,
    run_one,
    run_status,
    simulate_config,
    status_of,
    status_summary,
    status_word,
)

__all__ = [
    "CURVES", "RUNS_DIR", "STAMP", "STATUS_RULES", "STATUS_WORDS", "RunResult", "RunSpec",
    "build_controller", "check", "check_unlocked", "config_hash", "figure_keys",
    "guard_output", "lock_output", "lost_run", "model_of", "most_serious",
    "perturbation_of", "plan", "plan_runs", "preload_loops", "run_experiment", "run_many",
    "run_one", "run_status", "run_sweep", "run_sweeps", "simulate_config",
    "start_workers_early", "map_in_workers", "uncached",
    "status_of", "status_summary", "status_word", "sweep_keys", "warm", "write_outputs",
    "write_qps",
]
