"""How much work a config is, counted before any sweep point is resolved.

A run of a config is ``t_final / dt`` samples (:func:`bench.simulate.intervals`); at each
the controller steps once and the plant is integrated over the interval with
``substeps(dt, max_step)`` RK4 sub-steps (:mod:`bench.integrate`). With ``fl_hold = "v"``
an interval where the linearizing law reaches a bound is integrated again at ``clip_step``, and one
where it moves onto or off a bound at ``switch_step`` (:func:`bench.simulate.simulate`);
how many do is known only after the run. So two counts: the *estimate* integrates every
interval once at ``max_step``, the *upper bound* refines every interval (one pass at
``max_step``, one at ``clip_step``, one at ``switch_step``, where those are finer).

The runs are counted from the ``[sweep]`` section as :func:`bench.experiments.plan_runs`
makes them, without listing the points: a controller runs once per level for each
distinct combination of the sweep keys that apply to it (its own and the plant's), the
product of their list lengths for a grid.

:func:`refuse` stops a config past the ceiling (:data:`MAX_RUNS` runs,
:data:`MAX_SAMPLES` samples or :data:`MAX_SUBSTEPS` RK4 sub-steps at the upper bound),
naming the key that drives it; ``bench run`` calls it unless ``--yes``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bench.errors import ConfigError
from bench.integrate import substeps
from bench.simulate import intervals

#: Ceiling on the runs of one config (about 30 min of start-up and file writing alone).
MAX_RUNS = 100_000
#: Ceiling on the samples (controller steps) of all runs together (about 3 h at SAMPLE_S).
MAX_SAMPLES = 200_000_000
#: Ceiling on the RK4 sub-steps of all runs together, at the upper bound (about 3 h).
MAX_SUBSTEPS = 2_000_000_000
#: Rough cost of one RK4 sub-step [s], in Python (the loop over the objects' methods).
#: Measured on this 2-core machine, one process, 10 s runs of configs/flexjoint_caseA.toml
#: at max_step = dt and dt / 32: 3.0-3.3 us for mpc_fl, lqt_fl and sdre, 9.5 us for
#: mpc_tsf (whose law is evaluated at every stage).
SUBSTEP_S = 5e-6
#: Rough cost of one sample besides the sub-steps, the controller's step and the loop's
#: bookkeeping [s], in Python. Measured as above: 17 us mpc_fl, 22 us lqt_fl, 54 us sdre,
#: 79 us mpc_tsf; each controller's is this times its :data:`STEP_COST`.
SAMPLE_S = 40e-6
#: Rough cost of one run besides its samples [s], in Python: resolving and checking its
#: point, building it, writing its files (the 504 runs of configs/sweep_flexjoint_mpcfl.toml
#: took 25.7 s with --jobs 1 before the compiled engine, about 20 ms a run beyond its samples).
RUN_S = 0.02
#: A sample's cost against :data:`SAMPLE_S`, in Python (NMPC's CasADi SQP, which has no
#: compiled form: 1.6-12 ms a step, ``results/paper/timing.md``). Not named: 1. Also what
#: orders a pool's runs, the costliest first (:mod:`bench.experiments.runner`).
STEP_COST = {"mpc_tsf": 4.0, "sdre": 2.0, "nmpc": 100.0}
#: The same on the compiled engine, where a run has a compiled form (bench's plants and
#: controllers but NMPC) [s]: a sample, step and bookkeeping, by controller (the compiled
#: medians of ``results/paper/timing.md``: MPC-FL 0.54 us a step, SDRE 2.4-4.0, MPC-TSF
#: 38.7 on the joint and 120.5 on the arm); an RK4 sub-step (its four evaluations of the
#: plant and the law at 73 ns); a run besides its samples (the 504-run sweep: 5.5 ms a run
#: beyond its loop, and 2 ms checking its point).
COMPILED_SAMPLE_S = {"mpc_fl": 1e-6, "lqt_fl": 1e-6, "mpc_jl": 1.5e-6, "sdre": 4e-6,
                     "mpc_tsf": 80e-6}
COMPILED_SUBSTEP_S = 0.3e-6
COMPILED_RUN_S = 0.008
#: ``bench run`` notes the estimate on stderr when it is longer than this [s].
NOTE_S = 60.0


@dataclass(frozen=True)
class Workload:
    """The work of a config: runs, samples and RK4 sub-steps in all, and a rough time.

    ``substeps`` is the estimate (every interval at ``max_step``), ``substeps_max`` the
    upper bound (every interval refined); ``seconds`` is the estimate's time in one
    process at ``run_s``, ``sample_s`` and ``substep_s`` (:func:`costs`).
    """

    points: int
    runs: int
    samples_per_run: int
    substeps_per_sample: int
    substeps_per_sample_max: int
    #: The config's key for each factor: runs, samples per run, sub-steps per sample
    #: (at the estimate and at the upper bound).
    keys: tuple[str, str, str, str]
    #: A run's rough cost besides its samples, a sample's and a sub-step's [s], means over
    #: the config's runs (each on the engine it takes; :func:`estimate`).
    run_s: float = RUN_S
    sample_s: float = SAMPLE_S
    substep_s: float = SUBSTEP_S

    @property
    def samples(self) -> int:
        """Samples of all runs together."""
        return self.runs * self.samples_per_run

    @property
    def substeps(self) -> int:
        """RK4 sub-steps of all runs, every interval at ``max_step``."""
        return self.samples * self.substeps_per_sample

    @property
    def substeps_max(self) -> int:
        """RK4 sub-steps of all runs, every interval refined."""
        return self.samples * self.substeps_per_sample_max

    @property
    def seconds(self) -> float:
        """Rough time of the estimate in one process [s]."""
        return self.runs * self.run_s + self.samples * self.sample_s + \
            self.substeps * self.substep_s

    def describe(self) -> str:
        """Return the estimate in one line."""
        bound = f" (up to {self.substeps_max:.3g} where intervals are refined)" \
            if self.substeps_max > self.substeps else ""
        return (f"{_n(self.runs)} run(s) of {_n(self.samples_per_run)} samples, "
                f"{self.samples:.3g} samples and {self.substeps:.3g} RK4 sub-steps in all"
                f"{bound}, about {_duration(self.seconds)} in one process")


def estimate(cfg) -> Workload:
    """Return the work of a config; its sweep points need not be resolved.

    ``cfg`` is an :class:`~bench.config.ExperimentConfig`; its sweep section is read from
    ``cfg.raw`` (see :func:`bench.config.load`), so that this can run before the points are.

    Raises
    ------
    ConfigError
        If the ``[sweep]`` section is malformed.
    """
    from bench import sampling
    from bench import sweep as sw

    section = (cfg.raw or {}).get("sweep")
    n_levels = len(cfg.levels)
    per_ctrl = [_runs_of(section, c.label, cfg.source) for c in cfg.controllers]
    draws = sampling.count((cfg.raw or {}).get("robustness"))  # each draw: every run again
    runs = n_levels * sum(per_ctrl) * draws
    if draws > 1:
        runs_key = "robustness.draws"
    elif section is not None:
        runs_key = "sweep.grid" if "grid" in section else "sweep.cases"
    else:
        runs_key = "constraints.levels" if n_levels >= len(cfg.controllers) else "controller"
    samples = intervals(cfg.t_final, cfg.dt)  # a whole number: the config checked it
    samples_key = "experiment.dt" if 0.01 / cfg.dt > max(1.0, cfg.t_final / 100) \
        else "experiment.t_final"
    nsub = substeps(cfg.dt, cfg.max_step)
    nsub_max = nsub
    finest_key = "experiment.max_step"
    if cfg.fl_hold == "v":
        clip = substeps(cfg.dt, min(cfg.clip_step, cfg.max_step))
        switch = substeps(cfg.dt, min(cfg.switch_step, cfg.clip_step, cfg.max_step))
        if switch > nsub:  # as simulate: the refinement happens only then
            nsub_max = nsub + (clip if clip > nsub else 0) + switch
            finest_key = "experiment.switch_step" if switch > clip else "experiment.clip_step"
    each = [costs(cfg, c.name) for c in cfg.controllers]
    total = sum(per_ctrl)  # no runs: no cost to weigh, the Python figures stand
    mean = [sum(n * c[k] for n, c in zip(per_ctrl, each)) / total for k in range(3)] \
        if total else [RUN_S, SAMPLE_S, SUBSTEP_S]
    return Workload(sw.count(section, cfg.source) * draws, runs, samples, nsub, nsub_max,
                    (runs_key, samples_key, "experiment.max_step", finest_key), *mean)


def costs(cfg, controller: str) -> tuple[float, float, float]:
    """Return a rough ``(run, sample, sub-step)`` cost [s] of one controller's runs of ``cfg``.

    On the compiled engine (:data:`COMPILED_SAMPLE_S`) when the config's engine is not
    ``"python"`` and the plant's and the controller's classes have compiled forms (a
    ``kernel``), else in Python (:data:`SAMPLE_S` times :data:`STEP_COST`). Rough: within a
    few times of a run's time on this machine, to say minutes from hours.
    """
    from bench import registry

    def compiled(kind, name) -> bool:
        try:
            return "kernel" in vars(registry.find(kind, name))
        except Exception:  # noqa: BLE001 - not registered (yet): the Python estimate
            return False

    if cfg.engine != "python" and controller in COMPILED_SAMPLE_S and \
            compiled("plant", cfg.plant) and compiled("controller", controller):
        return COMPILED_RUN_S, COMPILED_SAMPLE_S[controller], COMPILED_SUBSTEP_S
    return RUN_S, SAMPLE_S * STEP_COST.get(controller, 1.0), SUBSTEP_S


def refuse(work: Workload, path, past: str = "`bench run --yes` runs past it") -> None:
    """Refuse work past the ceiling, naming the key that drives it.

    Raises
    ------
    ConfigError
        When the runs, the samples or the RK4 sub-steps (at the upper bound) are past
        :data:`MAX_RUNS`, :data:`MAX_SAMPLES` or :data:`MAX_SUBSTEPS`.
    """
    runs_key, samples_key, step_key, finest_key = work.keys
    factors = [(work.runs, runs_key, f"{_n(work.runs)} runs"),
               (work.samples_per_run, samples_key, f"{_n(work.samples_per_run)} samples a run")]
    if work.runs > MAX_RUNS:
        what, key = f"at most {MAX_RUNS:,} runs", runs_key
    elif work.samples > MAX_SAMPLES:
        what, key = f"at most {MAX_SAMPLES:.3g} samples in all", max(factors)[1]
    elif work.substeps_max > MAX_SUBSTEPS:
        what = f"at most {MAX_SUBSTEPS:.3g} RK4 sub-steps in all"
        per = work.substeps_per_sample_max
        factors.append((per, step_key if work.substeps > MAX_SUBSTEPS else finest_key,
                        f"{_n(per)} RK4 sub-steps a sample"))
        key = max(factors)[1]
    else:
        return
    raise ConfigError(path, key, f"{what} (the ceiling; {past}), got {work.describe()}",
                      show_got=False)


def _runs_of(section: dict | None, label: str, path) -> int:
    """Return the distinct points of one controller: those of its own and the plant's keys."""
    from bench import sweep as sw

    if section is None:
        return 1
    kind, value = sw.checked(section, path)

    def applies(key) -> bool:
        return str(key).rpartition(".")[0] in ("plant", label)

    if kind == "grid":
        return math.prod(len(v) for k, v in value.items() if applies(k))
    return len({repr(sorted((str(k), repr(v)) for k, v in c.items() if applies(k)))
                for c in value})


def _n(count: int) -> str:
    """Return a count for people: ``12,000``, or ``1e+300`` past a trillion (not 301 digits)."""
    return f"{count:,}" if count < 10**12 else f"{float(count):.3g}"


def _duration(seconds: float) -> str:
    """Return a rough duration in words."""
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= 2 * size:
            n = seconds / size
            return f"{n:.0f} {unit}" if n < 1e6 else f"{n:.3g} {unit}"
    return f"{seconds:.0f} s" if seconds >= 1 else "under 1 s"
