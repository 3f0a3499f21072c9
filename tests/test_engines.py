"""The compiled engine gives the Python engine's numbers (issue 13, item 6).

Every paper case (both plants, every controller with a compiled form, every constraint
level, Case B's clipped and switching intervals included) is run on both engines for a few
seconds, and the metrics must agree to 1e-9 (RMSE, overshoot, inputs) and 1e-6 s (rise
and settling), the trajectories to 1e-9 of their scale. The full-length runs are compared
by ``nox -s engines``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from bench import config, engine, experiments
from bench.kernels.base import NoCompiledForm

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
CASES = ("flexjoint_caseA", "flexjoint_caseB", "twolink_caseC", "twolink_caseD")
SECONDS = {"flexjoint_caseA": 6.0, "flexjoint_caseB": 6.0, "twolink_caseC": 3.0,
           "twolink_caseD": 3.0}
FIELDS = ("x", "y", "u_cmd", "u_raw", "u", "u_lo", "u_hi", "u_law_lo", "u_law_hi", "v")
COUNTS = ("clip_share", "bound_share", "qp_iterations", "qp_converged", "qp_failed",
          "fallback", "qp_inaccurate")
TIMES = ("rise_time_s", "settling_time_s")
VALUES = ("overshoot", "u_min", "u_max", "rmse", "y_final", "u_bound_share", "u_clip_share")


def _specs():
    out = []
    for name in CASES:
        cfg = config.load(CONFIGS / f"{name}.toml")
        cfg = dataclasses.replace(cfg, t_final=SECONDS[name], timeseries=False)
        for spec in experiments.plan(cfg):
            out.append(pytest.param(cfg, spec, id=f"{name}-{spec.slug}"))
    return out


def _close(a, b, tol):
    """Whether ``a`` is ``b`` to ``tol`` of ``max(1, |b|)``, NaN where ``b`` is NaN."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert (np.isnan(a) == np.isnan(b)).all()
    ok = ~np.isnan(b)
    if not ok.any():
        return True
    scale = max(1.0, float(np.abs(b[ok]).max()))
    return float(np.abs(a[ok] - b[ok]).max()) / scale <= tol


@pytest.mark.parametrize(("cfg", "spec"), _specs())
def test_engines_agree(cfg, spec):
    plant = cfg.make_plant()
    try:
        engine.compiled_form(plant, experiments.build_controller(spec.controller),
                             spec.bounds, cfg.reference, cfg.dt)
    except NoCompiledForm as exc:
        pytest.skip(f"no compiled form: {exc}")
    runs = {e: experiments.run_one(dataclasses.replace(cfg, engine=e), spec)
            for e in ("python", "compiled")}
    tp, tc = runs["python"].trajectory, runs["compiled"].trajectory
    assert (tp.engine, tc.engine) == ("python", "compiled")
    assert tc.status == tp.status
    for f in FIELDS:
        assert _close(getattr(tc, f), getattr(tp, f), 1e-9), f
    for f in COUNTS:
        assert np.array_equal(getattr(tc, f), getattr(tp, f)), f
    for rp, rc in zip(runs["python"].rows, runs["compiled"].rows):
        assert rc["status"] == rp["status"]
        for k in VALUES:
            a, b = rc.get(k, math.nan), rp.get(k, math.nan)
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-9 * max(1, abs(b)), k
        for k in TIMES:
            a, b = rc.get(k, math.nan), rp.get(k, math.nan)
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-6, k
