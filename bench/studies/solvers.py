"""``bench solvers``: every QP back end on the QPs the MPC controllers really solve.

1. **Instances.** MPC-FL and MPC-TSF are run in closed loop on the given configs at
   every constrained level, recording each QP (``bench run --record-qp`` does the same);
   up to ``per_run`` instances per run, evenly spaced, are kept. Families: ``siso_box``
   (the joint), ``mimo_box`` (the arm's MPC-TSF: bounds on ``u`` itself) and
   ``mimo_coupled`` (the arm's MPC-FL: ``u_min - C <= M v <= u_max - C``).
2. **Reference.** Each instance is solved exactly by enumerating its active sets (at most
   four rows) on the problem in ``zeta = R x`` coordinates, where ``P`` is the identity.
3. **Replay.** Each method solves every instance. A method is set up for ``(P, G)``
   (timed as *setup*) and then solves ``(q, h)`` (timed as *solve*, ``perf_counter_ns``
   around the call that returns the solution, the same clock for all); it is set up again
   only when ``P`` or ``G`` change (every sample for MPC-TSF and for coupled rows). The
   first ``warmup`` solves of each method and family are run and not timed. Every method
   receives the same data, ``(Omega, q, G, h)`` and the accurate factor ``R`` of ``Omega``:
   Hildreth uses ``R``; the qpsolvers adapter and the native APIs solve in ``zeta = R x``
   (the transform is inside their timed call); the *closed form* ``-Omega^-1 q`` (Eq. 40,
   constraints ignored) is the floor.
4. **Accuracy groups.** ``default`` (each solver's own defaults but for the iteration
   caps of :data:`CAPS`; Hildreth: ``tol = 1e-10``, 38 sweeps) and ``eps = 1e-3, 1e-6,
   1e-9``, translated to each solver's own settings (:data:`SETTINGS`). A solve succeeds
   when the method says so *and* its primal residual, dual residual and complementarity
   gap, computed here in ``zeta`` coordinates relative to the data's size, are at most the
   group's ``eps`` (1e-6 for ``default``).
5. **Statistics** per method, group and family: median and p90 solve time (of the solves
   that ran, and of the successful ones only), the shifted geometric mean of solve time
   (shift 10 µs, failures charged :data:`TIME_LIMIT`, as qpbenchmark does), median setup
   time, failed solves and success rate, the largest error of ``zeta`` against the
   reference, and Hildreth's share of solves that hit the iteration cap.
6. **Conclusions** (:func:`conclusions`): per family, the fastest back end among those
   that solved every instance with ``max_error`` within the group's eps, and its ratio
   to the next. The report (:data:`LEGEND`) says what every column and ``n/a`` mean; the
   figure draws the successful solves' times apart from the failure counts.
"""

from __future__ import annotations

import inspect
import itertools
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.linalg.lapack import dtrtri

from bench.config import ExperimentConfig
from bench.experiments import RunSpec, run_many
from bench.qp import installed
from bench.qp.hildreth import HildrethWorkspace
from bench.qp.problem import QPResult
from bench.qp.qpsolvers_backend import QpsolversWorkspace, osqp_settings

SHIFT = 10e-6  # [s], the shifted geometric mean's shift
#: Wall time a method may spend on one family [s]; the instances left after that are not
#: run, and count as failures charged the time limit (``skipped`` in the summary). Only a
#: method that fails slowly gets there: qpsolvers' ProxQP cannot cap ProxQP's inner
#: iterations (1,500 by default), and spends 2.4 s on each joint instance it fails at 1e-6.
BUDGET = 3.0
TIME_LIMIT = 10e-3  # [s], charged to a failed solve
GROUPS = {"default": None, "1e-3": 1e-3, "1e-6": 1e-6, "1e-9": 1e-9}
DEFAULT_CHECK = 1e-6

#: Iteration caps applied in every group, the default one included: without them a
#: solver that fails on an instance can spend seconds on it, charged the time limit anyway.
CAPS = {"proxqp": {"max_iter": 1000}, "osqp": {"max_iter": 10000},
        "piqp": {"max_iter": 500},
        "clarabel": {"max_iter": 500}}

#: How each solver's accuracy is set for a group's eps (the solver's own setting names).
SETTINGS = {
    "osqp": lambda e: {"eps_abs": e, "eps_rel": 0.0, "max_iter": 10000},
    "proxqp": lambda e: {"eps_abs": e, "eps_rel": 0.0, "max_iter": 1000},
    "piqp": lambda e: {"eps_abs": e, "eps_rel": 0.0},
    "daqp": lambda e: {"primal_tol": e, "dual_tol": e},
    "clarabel": lambda e: {"tol_gap_abs": e, "tol_gap_rel": 0.0, "tol_feas": e},
    "quadprog": lambda e: {},  # an exact active-set method: no tolerance to set
    "hildreth": lambda e: {"tol": e},
}


@dataclass
class Instance:
    """One recorded QP: ``min 1/2 x' P x + q' x`` s.t. ``G x <= h``, with ``P = R' R``."""

    family: str
    run: str
    P: np.ndarray
    R: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    n_active: int
    key: tuple  # identifies (P, G): a method is set up again when it changes
    record: dict  # the QP as the controller recorded it (with its own solution)
    zeta_ref: np.ndarray | None = None
    Rinv: np.ndarray | None = None


# --- instances ----------------------------------------------------------------------------
#: The controllers whose QPs are recorded and replayed.
QP_CONTROLLERS = ("mpc_fl", "mpc_tsf")


def check(cfgs: list[ExperimentConfig]) -> None:
    """Refuse, before any run, a config that gives no QP with rows to replay.

    Raises
    ------
    ConfigError
        Naming the config and ``constraints.levels`` (no bounded level) or ``controller``
        (no controller that solves QPs).
    """
    from bench.errors import ConfigError

    for cfg in cfgs:  # the controller first: without one, no level would help
        if not any(cc.name in QP_CONTROLLERS for cc in cfg.controllers):
            raise ConfigError(cfg.source, "controller", f"a controller that solves QPs "
                              f"({' or '.join(QP_CONTROLLERS)})",
                              [cc.name for cc in cfg.controllers])
        if not any(b.active for b in cfg.levels):
            raise ConfigError(cfg.source, "constraints.levels", "at least one bounded level "
                              "(a number or [lo, hi]) whose QPs have rows to replay",
                              [b.label for b in cfg.levels])


def collect(cfgs: list[ExperimentConfig], jobs: int = 2, per_run: int = 20,
            progress=None) -> list[Instance]:
    """Run the MPC controllers of ``cfgs`` at their constrained levels and record their QPs.

    Per run, ``per_run`` instances evenly spaced in time, and besides them up to
    ``per_run`` of those at which the controller's own Hildreth stopped at its cap.
    """
    pairs = []
    for cfg in cfgs:
        cfg = replace(cfg, timeseries=False, plots=False)
        for b in cfg.levels:
            if not b.active:
                continue
            for cc in cfg.controllers:
                if cc.name in QP_CONTROLLERS:
                    pairs.append((cfg, RunSpec(cc, b)))
    results = run_many(pairs, jobs, progress, record_qp=True)
    out = []
    for (cfg, spec), res in zip(pairs, results):
        qps = res.qps or []
        stride = max(1, -(-len(qps) // per_run))
        keep = qps[::stride]
        # and the instances at which the controller's own Hildreth stopped at its cap
        # (at most per_run of them): evenly spaced samples of a run that settles miss them
        kept = {id(r) for r in keep}
        capped = [r for r in qps if not r["converged"] and id(r) not in kept]
        keep += capped[::max(1, -(-len(capped) // per_run))]
        for r in keep:
            key = (id(r["Omega"]), r["G"].tobytes())
            out.append(Instance(r["family"], f"{cfg.name}:{spec.slug}", r["Omega"], r["R11"],
                                np.asarray(r["q"]), np.asarray(r["G"]), np.asarray(r["h"]),
                                r["n_active"], (f"{cfg.name}:{spec.slug}",) + key, r))
    for inst in out:
        _prepare(inst)
    return out


def _prepare(inst: Instance) -> None:
    Rinv, info = dtrtri(inst.R, lower=0)
    inst.Rinv = Rinv
    inst.zeta_ref = _reference(Rinv.T @ inst.q, inst.G @ Rinv, inst.h)


def _reference(qz: np.ndarray, Gz: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Solve ``min 1/2 |z|^2 + qz' z`` s.t. ``Gz z <= h`` exactly, by its active sets."""
    n, m = len(qz), len(h)
    best = None
    for k in range(m + 1):
        for S in itertools.combinations(range(m), k):
            S = list(S)
            Gs = Gz[S]
            if k:
                try:
                    lam = np.linalg.solve(Gs @ Gs.T, -(h[S] + Gs @ qz))
                except np.linalg.LinAlgError:
                    continue
                if np.any(lam < -1e-12):
                    continue
                z = -qz - Gs.T @ lam
            else:
                z = -qz
            if np.all(Gz @ z <= h + 1e-10 * (1 + np.abs(h))):
                f = 0.5 * z @ z + qz @ z
                if best is None or f < best[1] - 1e-14 * (1 + abs(f)):
                    best = (z, f)
    return best[0] if best is not None else np.full(n, np.nan)


# --- methods ------------------------------------------------------------------------------
class ClosedForm:
    """The unconstrained optimum ``-P^-1 q`` through the factor (Eq. 40): the floor."""

    def __init__(self, P, G, R):
        self.Rinv = dtrtri(R, lower=0)[0]
        self.m = G.shape[0]

    def solve(self, q, h):
        """Return the unconstrained optimum."""
        x = -(self.Rinv @ (self.Rinv.T @ q))
        return QPResult(x, np.zeros(self.m), True, 0, "solved")


class NativeOSQP:
    """OSQP through its own API: set up once per ``(P, G)``, then ``update`` and ``solve``."""

    def __init__(self, P, G, R, warm: bool, settings: dict):
        import osqp
        import scipy.sparse as sp

        self.Rinv = dtrtri(R, lower=0)[0]
        n, m = P.shape[0], G.shape[0]
        self.solver = osqp.OSQP()
        self.m = m
        self.solver.setup(P=sp.csc_matrix(np.eye(n)), q=np.zeros(n),
                          A=sp.csc_matrix(G @ self.Rinv), l=np.full(m, -np.inf),
                          u=np.zeros(m), **osqp_settings({"verbose": False,
                                                          "warm_starting": warm, **settings}))
        # OSQP 1.x warns at every solve that raise_error's default will change; say it
        self._solve_kw = ({"raise_error": False} if "raise_error" in
                          inspect.signature(self.solver.solve).parameters else {})

    def solve(self, q, h):
        """Update ``q`` and ``h`` and solve."""
        self.solver.update(q=self.Rinv.T @ q, u=h)
        r = self.solver.solve(**self._solve_kw)
        ok = r.info.status_val == 1
        x = self.Rinv @ r.x if r.x is not None else np.full(self.Rinv.shape[0], np.nan)
        return QPResult(x, np.asarray(r.y), ok, int(r.info.iter), r.info.status)


class NativeProxQP:
    """ProxQP's dense API: ``init`` once per ``(P, G)``, then ``update`` and ``solve``."""

    def __init__(self, P, G, R, warm: bool, eps: float | None):
        from proxsuite import proxqp

        self.Rinv = dtrtri(R, lower=0)[0]
        n, m = P.shape[0], G.shape[0]
        self.qp = proxqp.dense.QP(n, 0, m)
        if eps is not None:
            self.qp.settings.eps_abs, self.qp.settings.eps_rel = eps, 0.0
        self.qp.settings.max_iter = CAPS["proxqp"]["max_iter"]
        self.qp.settings.max_iter_in = 100  # the native API also caps the inner iterations
        self.qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
        self._solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        self.qp.init(np.eye(n), np.zeros(n), None, None, np.ascontiguousarray(G @ self.Rinv),
                     np.full(m, -1e20), np.zeros(m))
        if warm:
            # warm starting from a previous result needs one: ProxQP 0.8 crashes without it
            self.qp.solve()
            self.qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT

    def solve(self, q, h):
        """Update ``q`` and ``h`` and solve."""
        self.qp.update(g=self.Rinv.T @ q, u=h)
        self.qp.solve()
        r = self.qp.results
        return QPResult(self.Rinv @ r.x, np.asarray(r.z), r.info.status == self._solved,
                        int(r.info.iter), str(r.info.status))


class NativeDAQP:
    """DAQP's Python API, ``daqp.solve``: it takes the whole problem at every call."""

    def __init__(self, P, G, R, settings: dict):
        self.Rinv = dtrtri(R, lower=0)[0]
        n, m = P.shape[0], G.shape[0]
        self.H = np.eye(n)
        self.A = np.ascontiguousarray(G @ self.Rinv)
        self.lower = np.full(m, -1e30)
        self.sense = np.zeros(m, dtype=np.int32)
        self.settings = settings

    def solve(self, q, h):
        """Solve the whole problem."""
        import daqp

        x, _, flag, info = daqp.solve(self.H, self.Rinv.T @ q, self.A, np.asarray(h, float),
                                      self.lower, self.sense, **self.settings)
        return QPResult(self.Rinv @ x, np.asarray(info["lam"]), flag == 1, int(info["iterations"])
                        if "iterations" in info else -1, f"exitflag {flag}")


@dataclass(frozen=True)
class Method:
    """A named way of solving the instances, with a factory ``make(P, G, R)``."""

    name: str
    group: str
    make: object
    api: str  # "ours", "qpsolvers", "native" or "floor"


def methods(groups=tuple(GROUPS)) -> list[Method]:
    """Return every method: the closed form, Hildreth (both builds), qpsolvers, native APIs."""
    out = [Method("closed form", "-", lambda P, G, R: ClosedForm(P, G, R), "floor")]
    try:
        import numba  # noqa: F401
        impls = ("python", "numba")
    except ImportError:
        impls = ("python",)
    for g in groups:
        e = GROUPS[g]
        for impl in impls:
            opts = {} if e is None else SETTINGS["hildreth"](e)
            out.append(Method(f"hildreth[{impl}]", g, (lambda o, i: lambda P, G, R:
                              HildrethWorkspace(P, G, R, impl=i, **o))(opts, impl), "ours"))
        for s in installed():
            opts = dict(CAPS.get(s, {}))
            opts.update({} if e is None else SETTINGS.get(s, lambda e: {})(e))
            out.append(Method(f"qpsolvers:{s}", g, (lambda o, s: lambda P, G, R:
                              QpsolversWorkspace(P, G, R, solver=s, **o))(opts, s),
                              "qpsolvers"))
        if "osqp" in installed():
            o = dict(CAPS["osqp"])
            o.update({} if e is None else SETTINGS["osqp"](e))
            for warm in (True, False):
                out.append(Method(f"osqp native (warm {'on' if warm else 'off'})", g,
                                  (lambda o, w: lambda P, G, R: NativeOSQP(P, G, R, w, o))(
                                      o, warm), "native"))
        if "proxqp" in installed():
            for warm in (True, False):
                out.append(Method(f"proxqp native (warm {'on' if warm else 'off'})", g,
                                  (lambda e, w: lambda P, G, R: NativeProxQP(P, G, R, w, e))(
                                      e, warm), "native"))
        if "daqp" in installed():
            o = {} if e is None else SETTINGS["daqp"](e)
            out.append(Method("daqp native", g, (lambda o: lambda P, G, R:
                                                 NativeDAQP(P, G, R, o))(o), "native"))
    return out


# --- replay -------------------------------------------------------------------------------
def _check(inst: Instance, res: QPResult, eps: float) -> tuple[bool, float]:
    """Return (residuals within eps, error of zeta against the reference).

    Residuals are relative to the size of the data, ``1 + max(|q'|, |h|)`` in ``zeta``
    coordinates (the joint's ``q'`` reaches 1e5), and so is the error.
    """
    if res.x is None or not np.all(np.isfinite(res.x)):
        return False, math.inf
    z = inst.R @ res.x
    qz, Gz = inst.Rinv.T @ inst.q, inst.G @ inst.Rinv
    lam = np.asarray(res.lam, float) if res.lam is not None and len(res.lam) == len(inst.h) \
        else np.zeros(len(inst.h))
    lam = np.where(np.isfinite(lam), lam, 0.0)
    scale = 1.0 + max(float(np.abs(qz).max()), float(np.abs(inst.h).max()) if len(inst.h)
                      else 0.0)
    primal = float(max(0.0, np.max(Gz @ z - inst.h))) if len(inst.h) else 0.0
    dual = float(np.max(np.abs(z + qz + Gz.T @ lam)))
    gap = float(abs(lam @ (Gz @ z - inst.h))) if len(inst.h) else 0.0
    err = float(np.max(np.abs(z - inst.zeta_ref))) / scale
    tol = eps * scale
    ok = primal <= tol and dual <= tol and gap <= tol * scale and bool(np.all(lam >= -tol))
    return ok, err


def replay(instances: list[Instance], meths: list[Method], warmup: int = 5,
           progress=None, budget: float = BUDGET) -> pd.DataFrame:
    """Solve every instance with every method; return one row per solve.

    A method that has spent ``budget`` seconds on a family skips the rest of it (rows with
    status ``"skipped"``, counted as failures).
    """
    rows = []
    perf = time.perf_counter_ns
    families = sorted({i.family for i in instances})
    for k, m in enumerate(meths):
        eps = GROUPS.get(m.group) or DEFAULT_CHECK
        for fam in families:
            insts = [i for i in instances if i.family == fam]
            ws, key = None, None
            for i in insts[:warmup]:  # warm-up: run, do not time
                m.make(i.P, i.G, i.R).solve(i.q, i.h)
            spent = 0.0
            for i in insts:
                row = {"method": m.name, "group": m.group, "api": m.api, "family": fam,
                       "run": i.run, "n": len(i.q), "m": len(i.h), "n_active": i.n_active}
                if spent > budget:
                    rows.append(row | {"solve_s": math.nan, "setup_s": math.nan,
                                       "success": False, "converged": False,
                                       "error": math.inf, "iterations": -1, "cap_hit": False,
                                       "status": "skipped"})
                    continue
                setup_s = math.nan
                if ws is None or i.key != key:
                    t0 = perf()
                    ws = m.make(i.P, i.G, i.R)
                    setup_s = (perf() - t0) * 1e-9
                    key = i.key
                t0 = perf()
                try:
                    res = ws.solve(i.q, i.h)
                    err_text = ""
                except Exception as exc:  # a failure is a result
                    res, err_text = None, f"{type(exc).__name__}: {exc}"
                solve_s = (perf() - t0) * 1e-9
                spent += solve_s + (0.0 if math.isnan(setup_s) else setup_s)
                if res is None:
                    ok, err, conv, it, status = False, math.inf, False, -1, err_text
                else:
                    ok, err = _check(i, res, eps)
                    ok = ok and res.converged
                    conv, it, status = res.converged, res.iterations, res.status
                if m.api == "floor":
                    ok = ok and i.n_active == 0
                rows.append(row | {"solve_s": solve_s, "setup_s": setup_s, "success": bool(ok),
                                   "converged": bool(conv), "error": err, "iterations": it,
                                   "cap_hit": status == "max_iter", "status": status})
        if progress is not None:
            progress(k + 1, len(meths))
    return pd.DataFrame(rows)


def shifted_geometric_mean(times: np.ndarray, success: np.ndarray, shift: float = SHIFT,
                           limit: float = TIME_LIMIT) -> float:
    """Return qpbenchmark's shifted geometric mean of solve times, failures at ``limit``."""
    t = np.where(success, times, limit)
    return float(np.exp(np.mean(np.log(t + shift))) - shift)


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Return the statistics per method, accuracy group and family.

    Counts (``instances``, ``failed``, ``skipped``) are integers. Statistics that do not
    apply are NaN: ``median_ok_us``, ``p90_ok_us`` and ``sgm_ok_us`` (the successful
    solves' times) without a successful solve,
    ``p90_iterations`` for a method that reports no iteration count, ``cap_hits`` but for
    Hildreth, ``max_error`` without a finite solution.
    """
    rows = []
    for (m, g, fam), d in df.groupby(["method", "group", "family"], sort=False):
        ran = d[d.status != "skipped"]
        ok = d[d.success.astype(bool)]
        its = d.iterations[d.iterations >= 0]  # -1: not reported
        rows.append({"method": m, "group": g, "api": d.api.iloc[0], "family": fam,
                     "instances": len(d), "failed": int((~d.success.astype(bool)).sum()),
                     "skipped": len(d) - len(ran),
                     "median_us": ran.solve_s.median() * 1e6,
                     "p90_us": ran.solve_s.quantile(0.9) * 1e6,
                     "median_ok_us": ok.solve_s.median() * 1e6,
                     "p90_ok_us": ok.solve_s.quantile(0.9) * 1e6,
                     "sgm_ok_us": shifted_geometric_mean(ok.solve_s.to_numpy(),
                                                         np.ones(len(ok), bool)) * 1e6
                     if len(ok) else math.nan,
                     "sgm_us": shifted_geometric_mean(d.solve_s.fillna(0.0).to_numpy(),
                                                      d.success.to_numpy()) * 1e6,
                     "setup_median_us": d.setup_s.median() * 1e6,
                     "success_rate": d.success.mean(),
                     "max_error": float(d.error.replace(np.inf, np.nan).max()),
                     "p90_iterations": float(its.quantile(0.9)) if len(its) else math.nan,
                     "cap_hits": d.cap_hit.mean() if m.startswith("hildreth") else math.nan})
    return pd.DataFrame(rows)


# --- conclusions --------------------------------------------------------------------------
#: The accuracy group the conclusions are drawn in (and the figure and console show).
CONCLUDE = "1e-6"
#: A choice less than this many times faster than the next is called a tie: timings on a
#: shared machine move by some percent from one run to the next.
TIE = 1.1


@dataclass(frozen=True)
class Choice:
    """The back end to choose for a family, from the measured summary.

    ``method`` is the one with the lowest shifted geometric mean among the back ends (the
    closed form excluded) that solved every instance of the family in the group
    (``failed == 0``) with ``max_error <= eps``; ``None`` when none did. ``next_method``
    is the runner-up by the same rule.
    """

    family: str
    group: str
    eps: float
    method: str | None
    sgm_us: float
    median_us: float
    next_method: str | None
    next_sgm_us: float
    qualified: int  # back ends that qualify
    compared: int  # back ends compared (the closed form excluded)
    floor_median_us: float  # the closed form's median, the floor
    best_rate: str | None = None  # without a choice: the highest success rate
    best_rate_value: float = math.nan

    @property
    def ratio(self) -> float:
        """How many times faster (shifted geometric mean) than the runner-up."""
        return self.next_sgm_us / self.sgm_us if self.next_method else math.nan

    def text(self) -> str:
        """Return the conclusion as one Markdown sentence."""
        rule = (f"solved all instances with max_error <= {_sci(self.eps)} "
                f"(group `{self.group}`)")
        if self.method is None:
            return (f"**{self.family}**: no back end {rule}; the highest success rate is "
                    f"`{self.best_rate}`'s, {self.best_rate_value:.3f}.")
        out = (f"**{self.family}**: choose `{self.method}`, sgm {_us(self.sgm_us)} µs "
               f"(median {_us(self.median_us)} µs), ")
        if self.next_method:
            out += (f"{self.ratio:.2f}x faster than the next, `{self.next_method}` "
                    f"({_us(self.next_sgm_us)} µs")
            out += (f", less than {TIE - 1:.0%} apart: a tie on this measurement); "
                    if self.ratio < TIE else "); ")
        else:
            out += "the only one that qualifies; "
        out += f"{self.qualified} of {self.compared} back ends {rule}"
        if math.isfinite(self.floor_median_us):
            out += (f"; its median is {self.median_us / self.floor_median_us:.2f}x the "
                    f"closed-form floor's ({_us(self.floor_median_us)} µs)")
        return out + "."


def conclusions(summary: pd.DataFrame, group: str = CONCLUDE) -> list[Choice]:
    """Return, per family, the back end to choose in ``group`` (see :class:`Choice`).

    When ``group`` is not in the summary, the tightest group that is.
    """
    present = [g for g in GROUPS if g in set(summary.group)]
    if not present:
        return []
    if group not in present:
        group = present[-1]
    eps = GROUPS[group] or DEFAULT_CHECK
    out = []
    for fam in sorted(summary.family.unique()):
        d = summary[(summary.family == fam) & (summary.group == group)
                    & (summary.api != "floor")]
        good = d[(d.failed == 0) & (d.max_error <= eps)].sort_values(["sgm_us", "method"])
        floor = summary[(summary.family == fam) & (summary.api == "floor")].median_us
        floor_us = float(floor.iloc[0]) if len(floor) else math.nan
        best = d.sort_values(["success_rate", "sgm_us"], ascending=[False, True])
        first = good.iloc[0] if len(good) else None
        second = good.iloc[1] if len(good) > 1 else None
        out.append(Choice(
            fam, group, eps, first.method if first is not None else None,
            float(first.sgm_us) if first is not None else math.nan,
            float(first.median_us) if first is not None else math.nan,
            second.method if second is not None else None,
            float(second.sgm_us) if second is not None else math.nan,
            len(good), len(d), floor_us,
            best.method.iloc[0] if len(best) and first is None else None,
            float(best.success_rate.iloc[0]) if len(best) and first is None else math.nan))
    return out


# --- the report's formats -----------------------------------------------------------------
def _sci(v: float) -> str:
    """Return ``v`` in scientific notation to one digit, as the groups are named (1e-6)."""
    m, e = f"{v:.0e}".split("e")
    return f"{m}e{int(e)}"


def _us(v: float) -> str:
    """Return a time in µs: three significant digits, whole µs from 1000 on."""
    if not math.isfinite(v):
        return NA
    return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"


NA = "n/a"
#: How each column of the report's tables is printed: counts as integers, times in µs to
#: three digits, errors in scientific notation; NaN as :data:`NA`.
FORMATS = {
    "instances": lambda v: f"{int(v)}", "failed": lambda v: f"{int(v)}",
    "skipped": lambda v: f"{int(v)}", "median_us": _us, "p90_us": _us, "median_ok_us": _us,
    "p90_ok_us": _us, "sgm_ok_us": _us, "sgm_us": _us, "setup_median_us": _us,
    "success_rate": lambda v: f"{v:.3f}", "max_error": lambda v: f"{v:.1e}",
    "p90_iterations": lambda v: f"{v:.0f}", "cap_hits": lambda v: f"{v:.3f}",
}
#: What each column of the report's tables means, and what its ``n/a`` says.
LEGEND = {
    "method": "the back end and its API; `closed form` is `-Omega^-1 q` (Eq. 40), which "
              "ignores the constraints: the floor, right only where no row is active",
    "group": "accuracy group (settings above); `-`: none (the closed form)",
    "api": "`ours` (Hildreth), `qpsolvers` (through qpsolvers), `native` (the solver's own "
           "API), `floor` (the closed form)",
    "instances": "QPs replayed",
    "failed": "solves that did not succeed (the solver said so, or a residual above the "
              "group's eps, or an exception, or skipped)",
    "skipped": "instances not run, the method having spent its budget on the family",
    "median_us": "median solve time over the solves that ran, failed ones included [µs]",
    "p90_us": "90th percentile of the same [µs]",
    "median_ok_us": "median solve time over the successful solves only [µs]; n/a: none "
                    "succeeded",
    "p90_ok_us": "90th percentile of the same [µs]; n/a: none succeeded",
    "sgm_ok_us": "shifted geometric mean of the same [µs]; n/a: none succeeded",
    "sgm_us": "shifted geometric mean of solve time, each failure charged the time limit "
              "[µs]",
    "setup_median_us": "median time to set up for a new `(P, G)` [µs]",
    "success_rate": "share of the instances solved: 1 - failed / instances",
    "max_error": "largest `max|zeta - zeta_ref| / (1 + max(|q'|, |h|))` against the exact "
                 "reference; n/a: no finite solution",
    "p90_iterations": "90th percentile of the iterations the solver reports; n/a: it "
                      "reports none (qpsolvers' DAQP, quadprog and Clarabel adapters)",
    "cap_hits": "share of Hildreth's solves that stopped at its iteration cap; n/a: not "
                "Hildreth",
}
COLUMNS = list(LEGEND)


def table(d: pd.DataFrame) -> str:
    """Return the summary rows ``d`` as a Markdown table in the report's formats."""
    def cell(col, v):
        if isinstance(v, str):
            return v
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return NA
        return FORMATS.get(col, str)(v)

    cols = [c for c in COLUMNS if c in d.columns]
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for row in d[cols].itertuples(index=False):
        lines.append("| " + " | ".join(cell(c, v) for c, v in zip(cols, row)) + " |")
    return "\n".join(lines) + "\n"


# --- the whole benchmark ------------------------------------------------------------------
def run(cfgs: list[ExperimentConfig], out: Path, jobs: int = 2, per_run: int = 20,
        groups=tuple(GROUPS), progress=None) -> dict[str, Path]:
    """Record the instances, replay them on every method and write CSV, report and plot."""
    import json
    import platform

    from bench.experiments import write_qps
    from bench.results import atomic_write, versions

    t0 = time.perf_counter()
    instances = collect(cfgs, jobs, per_run, progress)
    t_collect = time.perf_counter() - t0
    meths = methods(groups)
    t0 = time.perf_counter()
    raw = replay(instances, meths)
    t_replay = time.perf_counter() - t0
    summary = summarize(raw)
    written = {}
    out.mkdir(parents=True, exist_ok=True)
    by_run: dict[str, list] = {}
    for i in instances:
        by_run.setdefault(i.run, []).append(i.record)
    for run_name, qps in by_run.items():
        p = out / "qp" / (run_name.replace(":", "__") + ".npz")
        write_qps(p, qps, cap=len(qps))
    atomic_write(out / "solves.csv", lambda p: raw.to_csv(p, index=False, float_format="%.6g"))
    atomic_write(out / "summary.csv", lambda p: summary.to_csv(p, index=False,
                                                               float_format="%.6g"))
    written["solves"], written["summary"] = out / "solves.csv", out / "summary.csv"
    fams = raw.groupby("family").agg(instances=("run", "size"))
    counts = {f: int(sum(i.family == f for i in instances)) for f in sorted(fams.index)}
    active = {f: float(np.mean([i.n_active > 0 for i in instances if i.family == f]))
              for f in counts}
    meta = {"machine": {"platform": platform.platform(), "python": platform.python_version()},
            "versions": versions() | {s: _version(s) for s in installed()},
            "configs": [str(c.source) for c in cfgs], "per_run": per_run,
            "instances": counts, "share_with_active_rows": active,
            "settings": {g: {s: SETTINGS.get(s, lambda e: {})(e) if e else "defaults"
                             for s in [*installed(), "hildreth"]}
                         for g, e in GROUPS.items() if g in groups},
            "time_limit_s": TIME_LIMIT, "shift_s": SHIFT, "budget_s": BUDGET,
            "collect_s": t_collect, "replay_s": t_replay}
    atomic_write(out / "report.md", lambda p: p.write_text(_report(summary, meta)))
    atomic_write(out / "meta.json", lambda p: p.write_text(json.dumps(meta, indent=2,
                                                                      default=str)))
    written["report"] = out / "report.md"
    written["plot"] = _plot(summary, out / "solvers.png")
    return written


def _version(name: str) -> str | None:
    from importlib import metadata

    for dist in (name, {"proxqp": "proxsuite"}.get(name, name)):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return None


def _report(summary: pd.DataFrame, meta: dict) -> str:
    lines = ["# bench solvers: QP back ends on the recorded MPC instances", "",
             f"Machine: {meta['machine']['platform']}, Python {meta['machine']['python']}.",
             "Versions: " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items() if v)
             + ".", "",
             "Instances per family: "
             + ", ".join(f"{k} {v}" for k, v in meta["instances"].items())
             + f" (at most {meta['per_run']} per run, evenly spaced, plus as many at which "
             f"the controller's Hildreth hit its cap); share with an active row at the "
             f"solution: "
             + ", ".join(f"{k} {v:.2f}" for k, v in meta["share_with_active_rows"].items())
             + ".", "",
             f"Recording took {meta['collect_s']:.1f} s and the replay {meta['replay_s']:.1f} s. "
             f"Shifted geometric mean: shift {meta['shift_s'] * 1e6:.0f} µs, a failed solve "
             f"charged {meta['time_limit_s'] * 1e3:.0f} ms. A method that spent "
             f"{meta['budget_s']:.0f} s on a family skipped the rest of it (`skipped`, "
             f"counted as failures; median and p90 are over the solves that ran).", "",
             "Settings per accuracy group (each solver's own names):", ""]
    for g, st in meta["settings"].items():
        lines.append(f"* `{g}`: " + "; ".join(f"{k} {v}" for k, v in st.items()))
    chosen = conclusions(summary)
    if chosen:
        lines += ["", "## What to choose", "",
                  "Per family, the fastest back end (lowest shifted geometric mean) among "
                  "those that solved every instance with `max_error` within the group's eps, "
                  "from the tables below:", ""]
        lines += [f"* {c.text()}" for c in chosen]
    lines += ["", "## Columns", "",
              f"Counts are integers, times in µs to three digits, errors in scientific "
              f"notation. `{NA}` marks a statistic that does not apply to the row, as said "
              f"per column:", ""]
    lines += [f"* `{k}`: {v}." for k, v in LEGEND.items()]
    lines.append("")
    for fam, d in summary.groupby("family"):
        order = {g: k for k, g in enumerate(["-", *GROUPS])}
        d = d.assign(_g=d.group.map(order)).sort_values(["_g", "sgm_us", "method"])
        lines += [f"## {fam}", "", table(d), ""]
    return "\n".join(lines)


def _plot(summary: pd.DataFrame, path: Path) -> Path:
    from bench import plots

    chosen = conclusions(summary)
    group = chosen[0].group if chosen else CONCLUDE
    plots.plot_solvers(path, summary, group, {c.family: c.method for c in chosen})
    return path
