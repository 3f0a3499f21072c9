"""From a resolved config to a sweep of closed-loop runs, result rows and files.

A run is one controller at one constraint level. Runs are independent; each
builds its own plant and controller. A run that diverges, or whose controller
fails, is data: its rows carry the status and the sweep goes on.
"""

from __future__ import annotations

import math
import os
import re
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench import engine
from bench.config import ControllerConfig, ExperimentConfig, require_members
from bench.controllers import CONTROLLERS, InputBounds
from bench.errors import BenchError, ConfigError, quiet_checks
from bench.metrics import output_metrics
from bench.plants.base import RUN_NEEDS, lacking
from bench.simulate import Trajectory, intervals


@dataclass(frozen=True)
class RunSpec:
    """One controller at one constraint level (at one sweep point, if the config has any).

    ``point`` is the sweep point, ``((key, value), ...)``, and ``key`` the run key (see
    :mod:`bench.sweep`), filled in by :func:`plan_runs`.
    """

    controller: ControllerConfig
    bounds: InputBounds
    point: tuple = ()
    key: str = ""

    @property
    def slug(self) -> str:
        """File-name stem of this run, with its run key when it has one."""
        stem = f"{self.controller.label}__{self.bounds.slug}"
        return f"{stem}__{self.key}" if self.key else stem


@dataclass
class RunResult:
    """A finished run: its trajectory (if it got one), its metric rows and wall time."""

    spec: RunSpec
    trajectory: Trajectory | None
    rows: list[dict] = field(default_factory=list)
    status: str = "ok"
    wall_s: float = 0.0
    traceback: str = ""
    qps: list | None = None
    resumed: bool = False  # read back from a saved run (``--resume``), not run now
    lost: bool = False  # failed for want of a worker process, not by itself: not saved


def build_controller(cc: ControllerConfig):
    """Return a new controller object for a config entry."""
    return CONTROLLERS[cc.name](params=cc.params, qp=cc.qp, qp_options=dict(cc.qp_options))


def plan(cfg: ExperimentConfig) -> list[RunSpec]:
    """Return the runs of one config: every controller at every constraint level."""
    return [RunSpec(c, b) for b in cfg.levels for c in cfg.controllers]


def plan_runs(cfg: ExperimentConfig) -> list[tuple[ExperimentConfig, RunSpec]]:
    """Return every run of the config, sweep points included, each with its run key.

    Without a ``[sweep]`` the runs are those of :func:`plan`; with one, every controller at
    every level at every point, point by point. A run's point keeps only the sweep keys
    that apply to it (its own controller's, the plant's and the model's), and a run met again at a
    later point (a controller the sweep does not vary) is the same run, with the same
    key, and is run once.
    """
    from bench import sweep

    out, seen = [], set()
    swept = sweep_keys(cfg)
    for point, c in (cfg.points or (((), cfg),)):
        resolved = c.resolved()
        given = dict(point)
        for spec in plan(c):
            key = sweep.run_key(resolved, spec.controller.label, spec.bounds.label)
            if key in seen:
                continue
            seen.add(key)
            own = []
            for k in swept:  # a key that a `cases` point leaves out: the value the run used
                if str(k).rpartition(".")[0] not in ("", "plant", "model",
                                                     spec.controller.label):
                    continue
                v = given[k] if k in given else sweep.value_of(resolved, k)
                if v is not sweep.UNSET:
                    own.append((k, v))
            out.append((c, RunSpec(spec.controller, spec.bounds, tuple(own), key)))
    return out


@quiet_checks
def check(cfg: ExperimentConfig, out: Path | None = None,
          progress: Callable[[int, int], None] | None = None) -> None:
    """Build every controller on the plant once, so that a bad setting fails before any run.

    With a sweep, every point's controllers are built too (each distinct one once), and a
    failure names the sweep key that set the value; ``progress(done, total)`` is called as
    each point is checked.

    Raises
    ------
    ConfigError
        Naming the controller entry (or sweep key) whose settings the plant rejects, or an
        output path (``out``, that is ``--out``, else ``experiment.output``) in a file.
    """
    from bench.results import check_destination

    _pin_blas_threads()  # it builds every controller: a small solve on two BLAS threads
    # that another process holds took 6 ms instead of 10 us
    key = "experiment.output" if out is None else "--out"
    check_destination(cfg.output if out is None else out, key, source=cfg.source)
    if out is not None:  # the config checked its names against its own folder's file system
        from bench.config import _check_name_lengths

        _check_name_lengths(cfg.source, cfg.name, cfg.controllers, cfg.levels, Path(out))
    seen: set[str] = set()
    _check_point(cfg, None, None, seen)
    for j, ((_, c), (where, keys)) in enumerate(zip(cfg.points, cfg.point_keys)):
        _check_point(c, where, keys, seen)
        if progress is not None:
            progress(j + 1, len(cfg.points))


def _check_point(cfg: ExperimentConfig, where: str | None, keys: dict | None,
                 seen: set[str]) -> None:
    """Build each controller of one point on its model, skipping those built before."""
    from bench import sweep

    plant = cfg.make_plant()
    require_members(cfg.source, cfg.plant, plant, RUN_NEEDS)
    model = cfg.make_model()  # what the controllers are built on (the plant, without one)
    for i, cc in enumerate(cfg.controllers):
        sig = repr((cfg.model_params, cc))
        if sig in seen:
            continue
        seen.add(sig)
        missing = lacking(model, getattr(CONTROLLERS[cc.name], "plant_needs", ()))
        for b in {b.label: b for b in cfg.levels}.values():
            try:
                build_controller(cc).reset(model, cfg.dt, b)
            except AttributeError:
                if not missing:
                    raise
                break  # a member the controller needs: said below
            except (ValueError, TypeError, np.linalg.LinAlgError, MemoryError) as exc:
                key, expected, got, show = f"controller[{i}]", \
                    f"settings that fit plant {cfg.plant!r} ({exc})", None, False
                if isinstance(exc, ValueError) and len(exc.args) == 3:
                    k, expected, got = exc.args  # (key, expected, got) from a parameter check
                    key, show = f"controller[{i}].{k}", True
                if keys:
                    skey = sweep.sweep_key_of(key, keys) or next(
                        (v for p, v in keys.items() if p.startswith(f"controller[{i}].")
                         or p.startswith(("plant.", "model."))), None)
                    if skey is not None:
                        key = f"{where}.{skey}"
                raise ConfigError(cfg.source, key, expected, got, show_got=show) from None
        if missing:
            raise ConfigError(cfg.source, f"controller[{i}]", f"a plant with "
                              f"{', '.join(missing)}, which {cc.name} needs (plant "
                              f"{cfg.plant!r} lacks it)", show_got=False)
        if cfg.engine == "compiled":
            _check_compiled(cfg, plant, cc, i)


def _check_compiled(cfg: ExperimentConfig, plant, cc: ControllerConfig, i: int) -> None:
    """Refuse ``engine = "compiled"`` for a controller (or plant) without a compiled form."""
    from bench.kernels.base import NoCompiledForm

    for b in {b.label: b for b in cfg.levels}.values():
        try:
            engine.compiled_form(plant, build_controller(cc), b, cfg.reference, cfg.dt,
                                 model_of(cfg))
        except NoCompiledForm as exc:
            raise ConfigError(cfg.source, "experiment.engine", f"a run with a compiled form "
                              f"for engine = 'compiled' (controller[{i}]: {exc}); 'auto' runs "
                              f"it on the Python engine", "compiled") from None


class _Recording:
    """Wraps a controller so that its Laguerre MPC records every QP it solves."""

    def __init__(self, ctrl):
        self.ctrl, self.qps = ctrl, []
        self.name = ctrl.name

    def reset(self, plant, dt, bounds):
        self.ctrl.reset(plant, dt, bounds)
        mpc = getattr(self.ctrl, "mpc", None)
        if mpc is not None:
            mpc.recorder = self.qps

    def step(self, t, x, r):
        return self.ctrl.step(t, x, r)

    @property
    def hold_law(self):
        """The controller's own (a recorded run takes the Python engine: no ``kernel``)."""
        return getattr(self.ctrl, "hold_law", None)


def simulate_config(cfg: ExperimentConfig, plant, controller, bounds) -> Trajectory:
    """Run one closed loop with the config's reference, sampling, integration and engine.

    The one way into the closed loop for every study (:func:`bench.engine.run`): the
    controller is built on the config's model (:func:`model_of`), ``plant`` integrated,
    under the config's noise, delay and disturbance (:func:`perturbation_of`).
    """
    return engine.run(plant, controller, bounds, cfg.reference, cfg.dt, cfg.t_final,
                      cfg.max_step, cfg.fl_hold, cfg.clip_step, cfg.state_limit,
                      cfg.switch_step, cfg.engine, model=model_of(cfg),
                      perturb=perturbation_of(cfg, plant))


def perturbation_of(cfg: ExperimentConfig, plant):
    """Return the run's :class:`bench.perturb.Perturbation` (its draw's noise stream)."""
    from bench import perturb

    draw = cfg.draw or {}
    return perturb.of(cfg.perturb, plant.state_names, draw.get("seed", 0),
                      draw.get("index", 0))


def model_of(cfg: ExperimentConfig):
    """Return the plant object controllers are built on: the ``[model]``'s, or ``None``.

    ``None`` (no ``[model]``, or one equal to the plant): the plant integrated is the model.
    """
    return cfg.make_model() if cfg.has_model else None


def run_one(cfg: ExperimentConfig, spec: RunSpec, record_qp: bool = False) -> RunResult:
    """Run one closed loop and compute its metric rows; failures become a status.

    With ``record_qp`` the QPs that an MPC controller solves are kept in ``RunResult.qps``.
    """
    t0 = time.perf_counter()
    plant = cfg.make_plant()
    if cfg.refused:  # a drawn plant that is not physical (bench.sampling): nothing to run
        res = RunResult(spec, None, status=f"failed: {cfg.refused}")
        res.rows = _rows(cfg, spec, plant, None, res.status)
        return res
    ctrl = build_controller(spec.controller)
    rec = _Recording(ctrl) if record_qp else None
    try:
        traj = simulate_config(cfg, plant, rec or ctrl, spec.bounds)
    except Exception as exc:  # the sweep boundary: record and go on
        msg = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
        res = RunResult(spec, None, status=msg, wall_s=time.perf_counter() - t0)
        res.rows = _rows(cfg, spec, plant, None, msg)
        res.traceback = traceback.format_exc()
        return res
    wall = time.perf_counter() - t0
    why: list[str] = []
    rows = _rows(cfg, spec, plant, traj, traj.status, why)
    return RunResult(spec, traj, rows, run_status(traj, why), wall,
                     qps=rec.qps if rec is not None else None)


#: The version of the rules by which a run's status is given (:func:`run_status`,
#: :func:`bench.metrics.output_metrics`, :func:`_unheld_band`); a run saved under other
#: rules is run again on resume. Raise it when a rule changes.
STATUS_RULES = 2
#: The first words of a run's status (see :func:`run_status`), most serious first.
STATUS_WORDS = ("failed", "diverged", "degraded", "not tracking", "ok")

#: The per-sample counts of a run that make it ``degraded``, and how a status names them.
_COUNTED = (("qp_failures", "QP failure"), ("qp_max_iter_hits", "cap hit"),
            ("qp_inaccurate", "inaccurate solve"), ("fallbacks", "fallback"))


def status_word(status: str) -> str:
    """Return the first word(s) of a status, one of :data:`STATUS_WORDS` (else the status)."""
    return next((w for w in STATUS_WORDS if status == w or status.startswith(f"{w}:")), status)


def most_serious(statuses) -> str:
    """Return the most serious of some statuses.

    In :data:`STATUS_WORDS` order; a status of no known word counts as the most serious.
    """
    def rank(st: str) -> int:
        w = status_word(st)
        return STATUS_WORDS.index(w) if w in STATUS_WORDS else -1
    return min(statuses, key=rank)


def status_summary(statuses) -> str:
    """Return how many statuses have each first word, most serious first: ``2 degraded, 3 ok``."""
    words = [status_word(str(st)) for st in statuses]
    order = [w for w in STATUS_WORDS if w in words] + sorted(set(words) - set(STATUS_WORDS))
    return ", ".join(f"{words.count(w)} {w}" for w in order)


def sample_counts(traj: Trajectory) -> dict[str, int]:
    """Return how many samples had a QP failure, a cap hit, an inaccurate solve, a fallback.

    Each sample counts once, under the first that applies: a failed QP (the controller kept
    its previous input) is not also a cap hit, and a capped solve that is also inaccurate is
    a cap hit. A fallback (the controller's own method failed, a slower one answered) is
    counted on its own.
    """
    failed = traj.qp_failed
    capped = ~traj.qp_converged & ~failed
    return {"qp_failures": int(np.sum(failed)), "qp_max_iter_hits": int(np.sum(capped)),
            "qp_inaccurate": int(np.sum(traj.qp_inaccurate & ~capped & ~failed)),
            "fallbacks": int(np.sum(traj.fallback))}


def _is_tracking_reason(reason: str) -> bool:
    """Whether a missing metric's reason means the output does not track (a no step does not)."""
    return "no step" not in reason.split(": ", 2)[:2]  # also "theta1: no step: ..."


def run_status(traj: Trajectory | None, reasons: Sequence[str] = (), failure: str = "") -> str:
    """Return the status of a run (or of one output of it): its first word says what happened.

    One of, the first that applies (details after the colon are for people):

    ``failed: <why>``
        the run raised (``failure``), or the controller did at a sample;
    ``diverged: at t = <t> s[; <counts>]``
        the state left the envelope (``experiment.state_limit``) at ``t``;
    ``degraded: <counts> of <N> samples[; not tracking: <why>]``
        some samples had a QP failure, a cap hit, an inaccurate solve or a fallback (only
        the nonzero counts are named, see :func:`sample_counts`); the numbers of such a run
        are not those of the controller as designed. If it does not track either, that
        follows;
    ``not tracking: <why>``
        the output is not within the settling band at the end of the run, or another metric
        does not exist (``reasons``, from :func:`bench.metrics.output_metrics`);
    ``ok``
        none of these. A run whose output starts at its reference (no step, no rise time)
        is ``ok: no step: ...`` if it stays within the band about it
        (:func:`bench.metrics.settling_time`).
    """
    if failure:
        return failure if failure.startswith("failed") else f"failed: {failure}"
    if traj is None:
        return "ok"
    if traj.status not in ("ok", "diverged"):
        return f"failed: {traj.status}"
    return status_of(sample_counts(traj), len(traj.qp_failed), reasons, traj.status,
                     traj.diverged_at)


def status_of(counts: dict[str, int], n_samples: int, reasons: Sequence[str] = (),
              ended: str = "ok", diverged_at: float = math.nan) -> str:
    """Return the status of :func:`run_status` from a run's counts and how it ended.

    ``counts`` has the keys of :func:`sample_counts`, ``ended`` is ``"ok"`` or
    ``"diverged"`` (at ``diverged_at``).
    """
    named = ", ".join(f"{n} {word}{'' if n == 1 else 's'}"
                      for (key, word) in _COUNTED if (n := int(counts.get(key, 0))))
    if named:
        named = f"{named} of {n_samples} samples"
    if ended == "diverged":
        return f"diverged: at t = {diverged_at:g} s" + (f"; {named}" if named else "")
    why = [r for r in reasons if _is_tracking_reason(r)]
    tracking = f"not tracking: {'; '.join(why)}" if why else ""
    if named:
        return f"degraded: {named}" + (f"; {tracking}" if tracking else "")
    if tracking:
        return tracking
    return f"ok: {'; '.join(reasons)}" if reasons else "ok"


def _unheld_band(plant, bounds: InputBounds, reference, y0, band: float) -> str:
    """Return why no rest within the settling band fits the bounds (empty if one may).

    The plant's equilibrium input (``plant.equilibrium``) at the reference and at the band's
    edges, on each output (all combinations): if for some input even the range of those
    misses its bounds, the output can be within the band only passing through it, however
    long it stays there in a run (a link that cannot be held, at the top of its swing).
    Unknown (no bounds, no equilibrium, no trajectory): empty.
    """
    import itertools

    if y0 is None or not bounds.active:
        return ""
    tols = [band * (abs(r - y) or max(abs(r), 1.0)) for r, y in zip(reference, y0)]
    try:
        us = [np.ravel(plant.equilibrium(list(ys))[1]) for ys in itertools.product(
            *[(r - t, r, r + t) for r, t in zip(reference, tols)])]
    except Exception:  # noqa: BLE001 - no verdict when the plant cannot say
        return ""
    for i, (lo, hi) in enumerate(zip(bounds.u_min, bounds.u_max)):
        need = [u[i] for u in us]
        if max(need) < lo or min(need) > hi:
            name = plant.input_names[i]
            return (f"the bounds cannot hold the output at rest anywhere in the band "
                    f"({name} = {min(need):.4g} to {max(need):.4g} needed): it passes through")
    return ""


def _rows(cfg, spec, plant, traj, status, why: list | None = None) -> list[dict]:
    """Return the metric rows of a run, one per output, each with its output's status.

    ``status`` is used as it is when there is no trajectory (a failed or a resumed run).
    ``why``, if given, receives every output's reasons for missing metrics, named by the
    output when the plant has several (for the run's own status).
    """
    rows = []
    unheld = _unheld_band(plant, spec.bounds, cfg.reference, traj.y[0] if traj is not None
                          and len(traj.t) > 1 else None, cfg.settling_band)
    qp = spec.controller.qp if solves_qp(spec.controller) else ""
    for i, out in enumerate(plant.output_names):
        j = min(i, plant.n_u - 1)  # the input paired with this output
        row = {"experiment": cfg.name, "plant": cfg.plant, "controller": spec.controller.label,
               "qp": qp, "constraint": spec.bounds.label, "output": out,
               "input": plant.input_names[j], "u_lower": float(spec.bounds.u_min[j]),
               "u_upper": float(spec.bounds.u_max[j]), "fl_hold": cfg.fl_hold, "dt": cfg.dt,
               "qp_failures": 0, "qp_max_iter_hits": 0,
               "qp_inaccurate": 0, "fallbacks": 0, "status": status, "run_key": spec.key,
               "timeseries": f"timeseries/{spec.slug}.csv" if cfg.timeseries and traj else ""}
        row.update(dict(spec.point))
        if traj is not None:
            row["engine"], row["compile_s"] = traj.engine, traj.compile_s
            row["diverged_at_s"] = traj.diverged_at
            row["status"] = run_status(traj)
        if traj is not None and len(traj.t) > 1:
            m = output_metrics(traj.t, traj.y[:, i], cfg.reference[i], traj.u_lo[:, j],
                               traj.u_hi[:, j], traj.bound_share[:, j], traj.compute_s,
                               cfg.settling_band, cfg.rise_limits, traj.clip_share[:, j])
            reasons = m.pop("reasons")
            if unheld and not math.isnan(m["settling_time_s"]):  # in the band, passing through
                reasons.append(unheld)
            row.update(m)
            row.update(sample_counts(traj))
            row["status"] = run_status(traj, reasons)
            if why is not None:
                why += [f"{out}: {r}" if plant.n_y > 1 else r for r in reasons]
        rows.append(row)
    return rows


def solves_qp(cc: ControllerConfig) -> bool:
    """Whether a controller solves a QP with its back end (``qp``): its class's ``solves_qp``.

    MPC-FL, MPC-TSF and MPC-JL do; LQT-FL, SDRE and NMPC (whose NLP solver is its own
    setting) do not, and their rows' ``qp`` is empty. A user's controller class without the
    attribute is taken to solve one (its rows name the back end, as before).
    """
    return bool(getattr(CONTROLLERS.get(cc.name), "solves_qp", True))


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
             trajectories: bool = True) -> list[RunResult]:
    """Run ``(config, spec)`` pairs, in ``jobs`` processes when ``jobs > 1``.

    Without ``trajectories`` the worker processes send back the rows only (a run's
    trajectory pickles to 150 kB a thousand samples, and passing it cost a sweep of
    short runs more than running them); a run in this process keeps its own.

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
    return _run_pool(jobs_list, jobs, progress, record_qp, trajectories)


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
    kinds = {}
    for cfg, spec in jobs_list:
        kind = (cfg.plant, spec.controller.name, cfg.fl_hold, cfg.engine, spec.bounds.active)
        if kind not in kinds and cfg.engine != "python" and not cfg.refused:
            kinds[kind] = (cfg, spec)
    todo = list(kinds.values())
    if jobs > 1:  # the workers load the cached loops; the others are compiled
        # a kind tried before in this process is not tried again: a loop numba will not
        # cache (NUMBA_OPT=0: "dynamic globals") would be compiled once more for nothing
        todo = [pair for kind, pair in kinds.items()
                if kind not in _WARMED and not _cached(*pair)]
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


def _context():
    """Return the multiprocessing context of the pools (:data:`START_METHOD`)."""
    import multiprocessing

    ctx = multiprocessing.get_context(START_METHOD)
    if START_METHOD == "forkserver":
        ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


#: What the fork server imports once, for every worker forked from it: bench's loop and
#: numba besides the modules a run unpickles (numba's import is 0.3 s a worker).
PRELOAD = ("__main__", "bench.experiments", "bench.engine.build", "bench.kernels.flexjoint",
           "bench.kernels.twolink", "bench.kernels.mpc_fl")


def start_workers_early(jobs: int) -> None:
    """Start the fork server now, so that its imports overlap this process's check.

    :func:`run_many`'s pools fork their workers from it; started at the first pool
    instead, its 0.8 s of imports came after the check, before any run. Does nothing for
    one job or without a fork server.
    """
    if jobs > 1 and START_METHOD == "forkserver":
        from multiprocessing import forkserver

        _context()
        forkserver.ensure_running()


#: The start method of the worker processes: ``forkserver`` where there is one (Linux; the
#: default from Python 3.14 on), else ``spawn``. Not ``fork``: the parent has threads (the
#: progress bar's), and a process forked while one of them holds a lock can hang.
START_METHOD = "forkserver" if os.name == "posix" and __import__("sys").platform != "darwin" \
    else "spawn"
#: What a worker process found wrong when it started (see :func:`_start_worker`).
_WORKER_ERROR: list[str] = []


def _run_pool(jobs_list, jobs, progress, record_qp, trajectories=True) -> list[RunResult]:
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
            blobs[i] = pickle.dumps((cfg, spec))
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

    # a worker that died took the pool's other runs with it: those go again, each alone,
    # so that only the run that kills its worker is lost
    for i in one_pool(sorted(blobs), jobs):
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
    those again one a pool.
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


def lost_run(cfg: ExperimentConfig, spec: RunSpec, why: str) -> RunResult:
    """Return a run that failed for want of a worker (``why``): its rows say so."""
    res = RunResult(spec, None, status=f"failed: {why}".splitlines()[0], lost=True)
    res.rows = _rows(cfg, spec, cfg.make_plant(), None, res.status)
    return res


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

    It starts with the parent's memo tables (:mod:`bench.memo`).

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

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except OSError:
            return True
        return True

    def watch():
        while os.getppid() == ppid and alive(parent):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="bench-parent-watch").start()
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
    for (name, key), blob in entries.items():
        try:
            registries[name][key] = pickle.loads(blob)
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
    """Run one pickled ``(config, spec)`` in a worker; a string says why it could not.

    Without ``trajectory`` the result goes back without it (its rows say all the rest).
    """
    import pickle

    try:
        cfg, spec = pickle.loads(blob)
        cfg.make_plant()
        build_controller(spec.controller)
    except Exception as exc:
        why = f"{type(exc).__name__}: {exc}"
        if _WORKER_ERROR:
            why += f"; on start-up: {'; '.join(_WORKER_ERROR)}"
        return (f"the worker process could not load what the run needs ({why}); make the "
                "module that defines it importable, or use --jobs 1")
    res = run_one(cfg, spec, record_qp)
    if not trajectory:
        res.trajectory = None
    return res


def run_experiment(cfg: ExperimentConfig,
                   progress: Callable[[RunSpec, RunResult], None] | None = None,
                   jobs: int = 1, record_qp: bool = False) -> list[RunResult]:
    """Run the whole sweep, calling ``progress`` after each run."""
    return run_many([(cfg, spec) for spec in plan(cfg)], jobs, progress, record_qp)


def write_qps(path: Path, qps: list[dict], cap: int = 2000) -> int:
    """Write recorded QPs to a compressed ``.npz``; at most ``cap`` of them, evenly spaced.

    ``Omega`` and its factor are stored once per distinct matrix (MPC-FL has one per run,
    MPC-TSF one per sample) and referenced by index. Returns the number written.
    """
    from bench.results import atomic_write

    if not qps:
        return 0
    stride = max(1, -(-len(qps) // cap))
    keep = qps[::stride]
    index, mats, facs, idx = {}, [], [], []
    for r in keep:
        k = id(r["Omega"])
        if k not in index:
            index[k] = len(mats)
            mats.append(r["Omega"])
            facs.append(r["R11"])
        idx.append(index[k])
    arrays = {
        "family": np.array([r["family"] for r in keep]),
        "Omega": np.array(mats), "R11": np.array(facs), "omega_index": np.array(idx),
        "q": np.array([r["q"] for r in keep]), "G": np.array([r["G"] for r in keep]),
        "h": np.array([r["h"] for r in keep]), "x": np.array([r["x"] for r in keep]),
        "lam": np.array([r["lam"] for r in keep]),
        "n_active": np.array([r["n_active"] for r in keep]),
        "iterations": np.array([r["iterations"] for r in keep]),
    }

    def write(p):
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    atomic_write(path, write)
    return len(keep)


def write_outputs(cfg: ExperimentConfig, results: list[RunResult], out: Path | None = None,
                  wall_s: float | None = None, timeseries: bool = True) -> dict[str, Path]:
    """Write ``metrics.csv``, time series, figures and metadata under the output folder.

    With ``timeseries=False`` the time series are taken as written already (by
    :func:`run_sweep`, as each run finished). A sweep with points draws its sweep
    figures (:func:`bench.plots.sweep_figures`) instead of one per level.
    """
    from bench import results as res_io

    out = Path(out or cfg.output)
    written = {}
    plant = cfg.make_plant()
    if cfg.timeseries and timeseries:
        for r in results:
            if r.trajectory is not None:
                res_io.write_timeseries(out / "timeseries" / f"{r.spec.slug}.csv",
                                        r.trajectory, plant, r.spec.bounds)
    for r in results:
        if r.qps:
            p = out / "qp" / f"{r.spec.slug}.npz"
            if write_qps(p, r.qps):
                written[f"qps {r.spec.slug}"] = p
    rows = [row for r in results for row in r.rows]
    written["metrics"] = out / "metrics.csv"
    frame = res_io.write_metrics(written["metrics"], rows)
    from bench import schema

    written["metrics schema"] = out / SCHEMA
    schema.write_metrics_schema(written["metrics schema"], cfg, frame=frame, plant=plant)
    if cfg.timeseries:
        written["timeseries schema"] = out / TIMESERIES_SCHEMA
        schema.write_timeseries_schema(written["timeseries schema"], cfg, plant)
        _warn_old_timeseries(out, results, [f["name"] for f in
                                            schema.timeseries_fields(plant)])
    figures = {}  # level (or sweep figure) -> "ok" or why its figure is missing
    names = {c.label: c.name for c in cfg.controllers}  # each controller's colour
    if cfg.plots and not cfg.points:
        from bench import plots  # matplotlib is imported only to draw (seconds)

        for b in cfg.levels:
            runs = [(r.spec.controller.label, _curves(r, out, plant)) for r in results
                    if r.spec.bounds == b]
            runs = [(label, c) for label, c in runs if c is not None]
            if runs:
                p = out / f"{cfg.name}__{b.slug}.png"
                title = f"{cfg.name}: {plant.name}, input constraint {b.label}"
                try:
                    plots.plot_level(p, runs, plant, b, cfg.reference, title, names)
                except Exception as exc:  # a figure is not worth the metrics: say so, go on
                    figures[b.label] = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
                    warnings.warn(f"{p}: figure not written ({figures[b.label]})",
                                  stacklevel=2)
                    continue
                figures[b.label] = "ok"
                written[f"figure {b.label}"] = p
    if cfg.plots and cfg.points and rows and figure_keys(cfg):  # draws of noise alone: none
        figures.update(_sweep_figures(cfg, rows, out, plant, written, names))
    written["metadata"] = out / "metrics.meta.json"
    res_io.write_metadata(written["metadata"], cfg.raw, {
        "resolved": cfg.resolved() | {"output": str(out)},  # --out, if it was given
        "source": str(cfg.source), "wall_time_s": wall_s,
        "engine": cfg.engine, "compiler": _compiler(),
        "runs": [{"run": r.spec.slug, "key": r.spec.key, "status": r.status,
                  "wall_s": r.wall_s, "resumed": r.trajectory is None and r.resumed,
                  "engine": _engine_of(r), "compile_s": _compile_s_of(r)}
                 for r in results], "figures": figures})
    return written


def sweep_keys(cfg: ExperimentConfig) -> list[str]:
    """Return the swept keys of a config, in the order of its ``[sweep]`` section."""
    return list(dict.fromkeys(k for point, _ in (cfg.points or ()) for k, _ in point))


def figure_keys(cfg: ExperimentConfig) -> list[str]:
    """Return the sweep keys the sweep figures are drawn against.

    Those of :func:`sweep_keys` but a robustness draw's index, seed and the model's
    parameters it holds at their nominal values (:mod:`bench.sampling`).
    """
    from bench.sampling import META_KEYS

    drawn = (cfg.raw or {}).get("robustness")
    held = {f"model.{n}" for n in (drawn.get("params") or {})} if isinstance(drawn, dict) \
        else set()
    return [k for k in sweep_keys(cfg) if k not in META_KEYS and k not in held]


def _sweep_figures(cfg: ExperimentConfig, rows: list[dict], out: Path, plant,
                   written: dict, names: dict) -> dict[str, str]:
    """Write the sweep's figures (:func:`bench.plots.sweep_figures`) under ``out/figures``.

    Returns each figure's status (``"ok"`` or why it is missing), by its file name; a
    figure that fails is said in a warning, and the others are still written.
    """
    from bench import plots  # matplotlib is imported only to draw (seconds)

    done = {}
    title = f"{cfg.name}: {plant.name}"
    figs = plots.sweep_figures(rows, figure_keys(cfg), plant, names, title)
    while True:
        try:
            name, fig = next(figs)
        except StopIteration:
            break
        except Exception as exc:  # a figure is not worth the metrics: say so, go on
            why = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
            done["figures/sweep"] = why
            warnings.warn(f"{out / 'figures'}: sweep figures not written ({why})",
                          stacklevel=3)
            break
        try:
            plots.save(fig, out / name, dpi=100)
        except Exception as exc:  # noqa: BLE001
            done[name] = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
            warnings.warn(f"{out / name}: figure not written ({done[name]})", stacklevel=3)
            continue
        done[name] = "ok"
        written[f"figure {name}"] = out / name
    return done


def _warn_old_timeseries(out: Path, results: list[RunResult], columns: list[str]) -> None:
    """Warn when resumed runs' time series lack columns the schema lists (an older bench)."""
    import csv
    import warnings

    old = 0
    for r in results:
        if not (r.resumed and r.rows and r.rows[0].get("timeseries")):
            continue
        try:
            with open(out / r.rows[0]["timeseries"], newline="", encoding="utf-8") as fh:
                head = next(csv.reader(fh), [])
        except OSError:
            continue
        old += head != columns
    if old:
        warnings.warn(f"{old} resumed run(s) have time series from an older bench, without "
                      f"columns that timeseries.schema.json lists; --overwrite runs them "
                      f"again", stacklevel=2)


def _engine_of(r: RunResult) -> str | None:
    """Return the engine that ran ``r``: its trajectory's, or a resumed run's saved rows'."""
    if r.trajectory is not None:
        return r.trajectory.engine
    engines = {row.get("engine") for row in (r.rows or []) if isinstance(row.get("engine"), str)}
    return engines.pop() if len(engines) == 1 else None


def _compile_s_of(r: RunResult) -> float | None:
    """Return the seconds ``r``'s compiled loop took to compile or load (``None``: none)."""
    if r.trajectory is not None:
        c = r.trajectory.compile_s
        return float(c) if c is not None and math.isfinite(c) else None  # JSON has no NaN
    values = [row.get("compile_s") for row in (r.rows or [])]
    values = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return values[0] if values and not r.resumed else None


def _compiler() -> str:
    """Return the compiler of the compiled engine and its version."""
    import numba

    return f"numba {numba.__version__}"


def _curves(r: RunResult, out: Path, plant):
    """Return the curves of a run for a figure: its trajectory, or its time-series file."""
    from bench.plots import Curves

    if r.trajectory is not None:
        return r.trajectory
    path = out / "timeseries" / f"{r.spec.slug}.csv"
    saved = out / RUNS_DIR / f"{r.spec.key}{CURVES}"
    if not path.exists() and saved.exists():
        with np.load(saved) as z:
            return Curves(z["t"], z["y"], z["u"])
    if not path.exists():
        return None
    import pandas as pd

    df = pd.read_csv(path)
    u = df[list(plant.input_names)].to_numpy()[:-1]
    return Curves(df["t"].to_numpy(), df[[f"y_{s}" for s in plant.output_names]].to_numpy(), u)


# --- sweeps that survive: per-run files, resume, and a guard on the output folder ------------
#: The folder, under the output, with one file per finished run, named by its run key.
RUNS_DIR = "runs"
#: The file that says which config the folder's results come from.
STAMP = "sweep.json"
#: The data dictionaries beside ``metrics.csv`` and of the time series (:mod:`bench.schema`).
SCHEMA, TIMESERIES_SCHEMA = "metrics.schema.json", "timeseries.schema.json"


def config_hash(cfg: ExperimentConfig, pairs: Sequence) -> str:
    """Return a hash of the resolved settings of every run (``pairs = plan_runs(cfg)``)."""
    import hashlib
    import json

    keys = [spec.key for _, spec in pairs]
    return hashlib.sha256(json.dumps([cfg.name, keys]).encode()).hexdigest()[:16]


def guard_output(cfg: ExperimentConfig, out: Path, resume: bool, overwrite: bool,
                 config: str) -> None:
    """Refuse to write over results of another config unless told to.

    ``config`` is the config's :func:`config_hash`.

    Raises
    ------
    ConfigError
        When ``out`` holds results whose stamp names other settings (or results with
        no stamp), and neither ``resume`` nor ``overwrite`` is set.
    """
    import json

    if resume or overwrite or not out.is_dir():
        return
    stamp = out / STAMP
    if stamp.exists():
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("config") == config:
            return
        what = f"those of {old.get('source', 'another config')} with other settings"
        if old.get("source") == str(cfg.source):
            what += " (the file was edited since, or --qp changed its runs)"
    elif (out / "metrics.csv").exists():
        what = "results without a stamp"
    else:
        return
    raise ConfigError(cfg.source, "experiment.output", f"a folder without another config's "
                      f"results ({out} holds {what}; pass --resume to reuse the runs that "
                      f"match, --overwrite to replace them, or another --out)", show_got=False)


#: The lock file that keeps a second writer out of an output folder while one writes there.
LOCK = ".bench.lock"
#: The sub-folders that bench writes files into (besides the output folder itself).
WRITTEN_DIRS = (RUNS_DIR, "timeseries", "qp", "figures")


def lock_output(out: Path, cfg: ExperimentConfig):
    """Take the output folder's lock (``<out>/.bench.lock``) and return its open file.

    The lock is an exclusive :func:`fcntl.flock` that the caller holds while it writes; the
    OS releases it when the process ends, however it ends, so a killed writer leaves no
    stale lock. Without ``fcntl`` (Windows) there is no lock and ``None`` is returned.

    Raises
    ------
    BenchError
        When another process holds the lock, naming its pid and when it started.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    import json
    import sys
    from datetime import datetime

    fh = open(out / LOCK, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        _refuse_locked(out, fh)
    fh.seek(0)
    fh.truncate()
    fh.write(json.dumps({"pid": os.getpid(), "started": datetime.now().isoformat(
        timespec="seconds"), "command": sys.argv, "config": str(cfg.source)}) + "\n")
    fh.flush()
    return fh


def check_unlocked(out: Path) -> None:
    """Refuse, before anything is printed or written, a folder another bench writes in.

    A look only (a shared lock tried and let go at once); :func:`lock_output`, which takes
    the lock, still decides. Nothing is created.

    Raises
    ------
    BenchError
        As :func:`lock_output`.
    """
    try:
        import fcntl

        fh = open(Path(out) / LOCK)
    except (ImportError, OSError):  # no lock file, no folder, not POSIX: nobody writes
        return
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            _refuse_locked(out, fh)


def _refuse_locked(out: Path, fh) -> None:
    """Raise the one-line error of a folder whose lock another process holds."""
    import json

    fh.seek(0)
    try:
        other = json.loads(fh.read())
    except ValueError:
        other = {}
    fh.close()
    raise BenchError(f"{out}: another bench process (pid {other.get('pid', '?')}, started "
                     f"{other.get('started', '?')}) is writing here; wait for it, or use "
                     f"another --out") from None


def _clean_partials(out: Path) -> None:
    """Remove bench's temporary files that a killed writer left (``.*.bench.tmp``).

    Only in the folders bench writes (the output folder, ``runs/``, ``timeseries/``,
    ``qp/``), and only with the folder's lock held, so that no live writer's file goes.
    """
    from bench.results import TMP_SUFFIX

    for sub in (".", *WRITTEN_DIRS):
        if (out / sub).is_dir():
            for p in (out / sub).glob(f".*{TMP_SUFFIX}"):
                p.unlink(missing_ok=True)


def _planned_files(cfg: ExperimentConfig, pairs: Sequence, record_qp: bool,
                   curves: bool = False) -> list[str]:
    """Return the files (relative to the output folder) that a sweep of ``pairs`` writes."""
    files = ["metrics.csv", "metrics.meta.json", SCHEMA]
    if cfg.timeseries:
        files.append(TIMESERIES_SCHEMA)
    for c, spec in pairs:
        files.append(f"{RUNS_DIR}/{spec.key}.json")
        if (curves or cfg.plots and not cfg.points) and not c.timeseries:
            files.append(f"{RUNS_DIR}/{spec.key}{CURVES}")
        if c.timeseries:
            files.append(f"timeseries/{spec.slug}.csv")
        if record_qp:
            files.append(f"qp/{spec.slug}.npz")
    if cfg.plots and not cfg.points:
        files += [f"{cfg.name}__{b.slug}.png" for b in cfg.levels]
    if cfg.plots and cfg.points:
        from bench.plots import SWEEP_METRICS  # drawn next, in this process

        for metric, *_ in SWEEP_METRICS:
            files.append(f"figures/sweep_{metric}.png")
            if len(figure_keys(cfg)) == 2:
                files.append(f"figures/sweep_{metric}_heatmap.png")
    return files


def _recorded_files(out: Path, old: dict) -> list[str]:
    """Return the files that the folder's stamp ``old`` says bench wrote there.

    A stamp written before the stamp listed them (no ``files``) implies them from the saved
    runs (``runs/*.json``, each naming its key and slug) and the experiment's name.
    """
    import json

    if isinstance(old.get("files"), list):
        return [str(f) for f in old["files"]]
    files = ["metrics.csv", "metrics.meta.json", SCHEMA, TIMESERIES_SCHEMA]
    for p in (out / RUNS_DIR).glob("*.json"):
        try:
            rec = json.loads(p.read_text())
            key, slug = str(rec["key"]), str(rec["run"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        files += [f"{RUNS_DIR}/{p.name}", f"timeseries/{slug}.csv", f"qp/{slug}.npz"]
        parts = slug.rsplit("__", 2)
        if "name" in old and len(parts) == 3 and parts[2] == key:
            files.append(f"{old['name']}__{parts[1]}.png")
    return files


def _remove_recorded(out: Path, files: Sequence[str]) -> None:
    """Remove the listed files (bench's own) from the output folder, and nothing else.

    Only paths inside the folder, and of the shapes bench writes: a listed file of another
    shape is not bench's, whatever the folder's record says (a record edited by hand, or
    another tool's), and stays.
    """
    shapes = re.compile(r"(metrics\.csv|metrics\.meta\.json|(metrics|timeseries)\.schema\.json|"
                        r"[^/]+__[^/]+\.png|"
                        rf"{RUNS_DIR}/[0-9a-f]+(\.json|{re.escape(CURVES)})|"
                        r"timeseries/[^/]+__[^/]+\.csv|qp/[^/]+__[^/]+\.npz|"
                        r"figures/sweep_[a-z0-9_]+\.png)")
    root = out.resolve()
    for f in files:
        p = (out / f).resolve()
        if root not in p.parents or p.name in (STAMP, LOCK):  # never outside the folder
            continue
        if shapes.fullmatch(p.relative_to(root).as_posix()):
            p.unlink(missing_ok=True)


def _save_run(out: Path, cfg: ExperimentConfig, res: RunResult, plant,
              figures: bool = False) -> None:
    """Write a finished run's time series (if configured), then its rows.

    With ``figures`` (the sweep draws figures) and no time series, the curves a figure
    needs go to ``runs/<key>.curves.npz``, so that a resumed run is drawn too. The rows
    last, so that a run counts as done only when all its files are in place. The record
    names the code that made it (:func:`bench.kernels.base.code_key`) and the config's
    engine setting, for a reader that reuses only what this code would make now.
    """
    import json

    from bench import results as res_io
    from bench.kernels import base

    if cfg.timeseries and res.trajectory is not None:
        res_io.write_timeseries(out / "timeseries" / f"{res.spec.slug}.csv", res.trajectory,
                                plant, res.spec.bounds)
    elif figures and res.trajectory is not None:
        tr = res.trajectory

        def write(p):
            with open(p, "wb") as fh:
                np.savez(fh, t=tr.t, y=tr.y, u=tr.u)

        res_io.atomic_write(out / RUNS_DIR / f"{res.spec.key}{CURVES}", write)
    record = {"key": res.spec.key, "run": res.spec.slug, "status": res.status,
              "wall_s": res.wall_s, "rows": res.rows,
              "has_timeseries": bool(cfg.timeseries and res.trajectory is not None),
              "status_rules": STATUS_RULES, "code": base.code_key(), "engine": cfg.engine}
    res_io.atomic_write(out / RUNS_DIR / f"{res.spec.key}.json",
                        lambda p: p.write_text(json.dumps(record, default=float)))


#: How the file with a run's curves for its figure ends (``runs/<key>.curves.npz``).
CURVES = ".curves.npz"


def _load_run(out: Path, cfg: ExperimentConfig, spec: RunSpec, plant,
              figures: bool = False, record_qp: bool = False,
              code: str | None = None) -> RunResult | None:
    """Return the saved result of a run, or ``None`` if it has none (or a damaged one).

    What the run key does not cover (the experiment's name, the file names, the sweep
    columns) is taken from the current config, as a fresh run would write it. A run is not
    done when it lacks what the current config wants written: a time series the config
    wants (saved while ``timeseries`` was false, or its file gone), or, with ``figures``,
    the curves its figure needs, or with ``record_qp`` its recorded QPs; nor when its rows
    are not one per output (damaged); nor when it was saved under older status rules
    (:data:`STATUS_RULES`), whose statuses would not say what a fresh run's say. With
    ``code`` (a :func:`bench.kernels.base.code_key`), a run saved by other code or under
    another ``experiment.engine`` setting is not done either (``bench compare``'s reuse;
    ``--resume`` trusts the run key alone).
    """
    import json

    path = out / RUNS_DIR / f"{spec.key}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    rows = record.get("rows") if isinstance(record, dict) else None
    if not isinstance(record, dict) or record.get("key") != spec.key or \
            not isinstance(rows, list) or len(rows) != len(plant.output_names) or \
            not all(isinstance(r, dict) for r in rows):
        return None
    if record.get("status_rules") != STATUS_RULES:  # its status says what it said then
        return None
    if code is not None and (record.get("code"), record.get("engine")) != (code, cfg.engine):
        return None
    if record_qp and not (out / "qp" / f"{spec.slug}.npz").exists() and \
            not str(record.get("status", "")).startswith("failed"):
        return None  # its recorded QPs were asked for and are not there
    ts = out / "timeseries" / f"{spec.slug}.csv"
    ran = not str(record.get("status", "")).startswith("failed")  # it has a trajectory
    if cfg.timeseries and ran and not (record.get("has_timeseries") and ts.exists()):
        return None
    if figures and ran and not ts.exists() and not _curves_readable(
            out / RUNS_DIR / f"{spec.key}{CURVES}"):
        return None  # its figure's curves are missing or damaged: it runs again
    from bench.results import METRIC_COLUMNS

    fresh = _rows(cfg, spec, plant, None, "ok")
    rows = []
    for old, new in zip(record["rows"], fresh):
        # the fresh row, with the saved run's metrics and results over it (a result it
        # lacks, from a column added since, keeps the fresh default)
        row = new | {k: v for k, v in old.items()
                     if k in METRIC_COLUMNS and (k not in new or k in _RESULT_KEYS)}
        row["timeseries"] = f"timeseries/{spec.slug}.csv" if cfg.timeseries and \
            record.get("has_timeseries") else ""
        rows.append(row)
    status = record.get("status", "ok")
    return RunResult(spec, None, rows, status, float(record.get("wall_s", 0.0)), resumed=True)


def _curves_readable(path: Path) -> bool:
    """Whether ``path`` is a whole curves file (``t``, ``y``, ``u``) of :func:`_save_run`."""
    try:
        with np.load(path) as z:
            return all(z[k].size >= 0 for k in ("t", "y", "u"))
    except Exception:  # noqa: BLE001 - missing, truncated, not a zip, not ours: a miss
        return False


#: Row entries that are results of the run (kept from a saved run on resume); the others
#: (names, labels, sweep values) are rebuilt from the current config.
_RESULT_KEYS = frozenset({"status", "qp_failures", "qp_max_iter_hits", "qp_inaccurate",
                          "fallbacks", "diverged_at_s", "timeseries"})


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
               outputs: bool = True) -> list[tuple[list[RunResult], dict[str, Path]]]:
    """:func:`run_sweep` of several ``(config, output folder)`` at once: the one sweep runner.

    Every study goes through it: ``bench run`` (one config), ``bench robust`` (each
    perturbation's draws and nominal run) and ``bench compare`` (the paper's cases). All
    their runs go to one pool (or cluster), the costliest first (:func:`_cost`), so that
    the workers finish together and start once; each run is saved in its own config's
    folder as it finishes, and each folder gets its files at the end. Returns
    ``(results, files written)`` per config, in ``work`` order.

    ``code`` (a :func:`bench.kernels.base.code_key`): with ``resume``, a saved run is
    reused only if this code made it, under the same ``experiment.engine`` setting
    (``bench compare``'s reuse; ``--resume`` trusts the run key alone). Without
    ``outputs`` no ``metrics.csv``, metadata or figures are written (the caller makes
    its own from the results; the runs are saved all the same).
    """
    from contextlib import ExitStack

    work = [(cfg, Path(out)) for cfg, out in work]
    plans = []
    for cfg, out in work:
        pairs = plan_runs(cfg)
        chash = config_hash(cfg, pairs)
        guard_output(cfg, out, resume, overwrite, chash)
        for sub in WRITTEN_DIRS:  # found before a run, not after the first one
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
                                      record_qp, curves, code, outputs)
    finally:
        if client is not None:
            client.close()  # closed already when the runs went to it; closing twice is fine


#: Rough cost of a run's sample against MPC-FL's, to hand out the costliest runs first.
_STEP_COST = {"mpc_tsf": 4.0, "sdre": 2.0, "nmpc": 60.0}
#: The same for the engines: the kernels interpreted (SDRE's step 2 ms against 10 µs).
_ENGINE_COST = {"python": 50.0}


def _cost(cfg: ExperimentConfig, spec: RunSpec) -> float:
    """Return a rough cost of a run, to order a pool's runs (:func:`run_sweeps`)."""
    return _STEP_COST.get(spec.controller.name, 1.0) * cfg.t_final / cfg.dt * \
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
        self.by_key = {s.key: c for c, s in pairs}

    def forget_stamp(self) -> None:
        """Nothing ran (e.g. no scheduler there): leave no new stamp behind."""
        if self.new_stamp and not any((self.out / RUNS_DIR).glob("*.json")):
            (self.out / STAMP).unlink(missing_ok=True)


def _run_sweeps_locked(work, plans, jobs, scheduler, resume, overwrite, progress, record_qp,
                       curves, code, outputs):
    """:func:`run_sweeps` with the output folders made and their locks held."""
    import time as _time

    folders = [_Folder(cfg, out, pairs, chash, resume, overwrite, record_qp, curves, code)
               for (cfg, out), (pairs, chash) in zip(work, plans)]
    todo = [(f, c, s) for f in folders for c, s in f.pairs if s.key not in f.done]
    order = sorted(range(len(todo)), key=lambda i: -_cost(todo[i][1], todo[i][2]))
    owner = {id(todo[i][2]): todo[i][0] for i in order}  # run_many hands back our spec

    def finished(spec, res):
        f = owner[id(spec)]
        if not res.lost:
            _save_run(f.out, f.by_key[spec.key], res, f.plant, f.figures)
        if progress is not None:
            progress(spec, res)

    t0 = _time.perf_counter()
    try:
        ran = run_many([todo[i][1:] for i in order], jobs, finished, record_qp, scheduler,
                       trajectories=any(f.cfg.timeseries or f.figures for f in folders))
    except BenchError:
        for f in folders:
            f.forget_stamp()
        raise
    wall = _time.perf_counter() - t0
    new = {(id(todo[i][0]), todo[i][2].key): r for i, r in zip(order, ran)}
    out = []
    for f in folders:
        results = [f.done.get(s.key) or new[id(f), s.key] for _, s in f.pairs]
        written = write_outputs(f.cfg, results, f.out, wall, timeseries=False) if outputs \
            else {}
        out.append((results, written))
    return out
