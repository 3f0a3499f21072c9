import dataclasses
import math

import numpy as np
import pytest

from bench import config as cfg_mod
from bench.studies import solvers
from tests.conftest import CONFIGS


def test_shifted_geometric_mean_is_qpbenchmarks():
    t = np.array([1e-6, 1e-5, 1e-4])
    ok = np.array([True, True, False])
    expected = math.exp(np.mean(np.log(np.array([1e-6, 1e-5, solvers.TIME_LIMIT]) + 1e-5))) - 1e-5
    assert solvers.shifted_geometric_mean(t, ok) == pytest.approx(expected)
    assert solvers.shifted_geometric_mean(np.full(3, 2e-6), np.ones(3, bool)) == \
        pytest.approx(2e-6)


@pytest.fixture(scope="module")
def instances():
    cfgs = []
    for name in ("flexjoint_caseB", "twolink_caseD"):
        c = cfg_mod.load(CONFIGS / f"{name}.toml")
        cfgs.append(dataclasses.replace(c, t_final=1.0, levels=c.levels[-1:]))
    return solvers.collect(cfgs, jobs=1, per_run=15)


def test_instances_have_every_family_and_an_exact_reference(instances):
    assert {i.family for i in instances} == {"siso_box", "mimo_box", "mimo_coupled"}
    from bench.qp.hildreth import HildrethWorkspace

    for i in instances:
        res = HildrethWorkspace(i.P, i.G, i.R, max_iter=100000, tol=1e-15).solve(i.q, i.h)
        z = i.R @ res.x
        scale = 1 + np.abs(i.Rinv.T @ i.q).max()
        assert np.abs(z - i.zeta_ref).max() / scale < 1e-8


def test_replay_reports_every_method_and_family(instances):
    meths = [m for m in solvers.methods(("default", "1e-6"))
             if m.name in ("closed form", "hildreth[python]", "qpsolvers:daqp", "daqp native")
             or m.name.startswith("proxqp native")]
    df = solvers.replay(instances, meths, warmup=1)
    s = solvers.summarize(df)
    assert set(s.family) == {"siso_box", "mimo_box", "mimo_coupled"}
    assert (s.median_us > 0).all() and (s.sgm_us > 0).all()
    exact = s[s.method.isin(["qpsolvers:daqp", "daqp native"])]
    assert (exact.success_rate > 0.8).all()
    # the closed form ignores the constraints: right exactly where none is active
    for fam in ("siso_box", "mimo_box", "mimo_coupled"):
        share = np.mean([i.n_active == 0 for i in instances if i.family == fam])
        rate = s[(s.method == "closed form") & (s.family == fam)].success_rate.iloc[0]
        assert rate == pytest.approx(share)
