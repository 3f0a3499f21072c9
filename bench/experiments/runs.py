"""One run: the closed loop on the config's model and perturbations, its rows, its status.

:func:`run_one` builds the plant and the controller and runs them through the engines' one
entry (:func:`simulate_config`, :func:`bench.engine.run`); an exception there is the run's
``failed`` status, not the sweep's end. :func:`run_status` says what a finished run is
(``ok``, ``not tracking``, ``degraded``, ``diverged``, ``failed``; :data:`STATUS_WORDS`)
from its trajectory and metric rows (:func:`_rows`).
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Sequence

import numpy as np

from bench import engine, registry
from bench.config import ControllerConfig, ExperimentConfig
from bench.controllers import InputBounds
from bench.experiments.plan import RunResult, RunSpec, build_controller
from bench.metrics import output_metrics
from bench.simulate import Trajectory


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
    return bool(getattr(registry.find("controller", cc.name), "solves_qp", True))


def lost_run(cfg: ExperimentConfig, spec: RunSpec, why: str) -> RunResult:
    """Return a run that failed for want of a worker (``why``): its rows say so."""
    res = RunResult(spec, None, status=f"failed: {why}".splitlines()[0], lost=True)
    res.rows = _rows(cfg, spec, cfg.make_plant(), None, res.status)
    return res
