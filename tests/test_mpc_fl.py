import numpy as np
import pytest

from bench.controllers import InputBounds, MpcFl, MpcFlParams
from bench.plants import FlexJoint


def states(n=40, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.5, -1, -0.5, -1], [1.0, 1, 1.0, 1], size=(n, 4))


def fresh(bounds, **kw):
    c = MpcFl(MpcFlParams(**kw))
    c.reset(FlexJoint(), 0.01, bounds)
    return c


def test_wide_bounds_give_the_closed_form_of_eq40():
    r = np.array([0.6])
    for x in states():
        a = fresh(InputBounds.none(1))
        b = fresh(InputBounds((-1e6,), (1e6,)))
        ra, rb = a.step(0, x, r), b.step(0, x, r)
        np.testing.assert_allclose(rb.v, ra.v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rb.u, ra.u, rtol=1e-10, atol=1e-10)
        assert rb.qp_iterations == 1  # Hildreth's first sweep finds no active row


def test_active_bound_is_met_exactly_and_inactive_one_changes_nothing():
    # the states and v of an unconstrained Case A run, where u goes from 0 to 5.5 N m
    from bench.simulate import simulate

    tr = simulate(FlexJoint(), MpcFl(), InputBounds.none(1), [0.6], 0.01, 20.0, 0.0025, "v")
    r = np.array([0.6])
    free, tight = fresh(InputBounds.none(1)), fresh(InputBounds((-3.0,), (3.0,)))
    seen_active = seen_inactive = 0
    for k in range(1, len(tr.u), 7):
        free.v = tight.v = tr.v[k - 1].copy()
        u_free = free.step(0, tr.x[k], r).u[0]
        res = tight.step(0, tr.x[k], r)
        if abs(u_free) > 3.0:
            seen_active += 1
            assert res.u[0] == pytest.approx(np.sign(u_free) * 3.0, abs=1e-9)
            assert res.qp_iterations >= 2
        else:
            seen_inactive += 1
            assert res.u[0] == pytest.approx(u_free, abs=1e-9)
        assert res.qp_converged
    assert seen_active > 10 and seen_inactive > 10


def test_asymmetric_bounds():
    r = np.array([0.6])
    for x in states(50, seed=2):
        res = fresh(InputBounds((-0.2,), (3.0,))).step(0, x, r)
        assert -0.2 - 1e-9 <= res.u[0] <= 3.0 + 1e-9


def test_v_is_advanced_from_the_optimal_rate():
    c = fresh(InputBounds.none(1))
    x, r = np.zeros(4), np.array([0.6])
    chi = c.chi(x, r)
    vdot = -(c.mpc.K_mpc @ chi)
    res = c.step(0, x, r)
    np.testing.assert_allclose(res.v, 0.01 * vdot, rtol=1e-14)
    # at rest at the origin chi = [0, 0, 0, 0, -0.6]: only the tracking error drives it
    np.testing.assert_allclose(chi, [0, 0, 0, 0, -0.6])


def test_state_independent_data_is_built_once(monkeypatch):
    from bench.controllers import laguerre
    from bench.qp import hildreth

    calls = {"prediction": 0, "workspace": 0}
    orig_pred, orig_ws = laguerre.PredictionBuilder.__call__, hildreth.HildrethWorkspace.__init__

    def count_pred(self, *a, **k):
        calls["prediction"] += 1
        return orig_pred(self, *a, **k)

    def count_ws(self, *a, **k):
        calls["workspace"] += 1
        return orig_ws(self, *a, **k)

    monkeypatch.setattr(laguerre.PredictionBuilder, "__call__", count_pred)
    monkeypatch.setattr(hildreth.HildrethWorkspace, "__init__", count_ws)
    c = fresh(InputBounds((-1.0,), (1.0,)))
    assert calls == {"prediction": 1, "workspace": 1}
    for x in states(20):
        c.step(0, x, np.array([0.6]))
    assert calls == {"prediction": 1, "workspace": 1}


@pytest.mark.parametrize("bad", [dict(Q=[1.0, 2.0]), dict(R=[1.0, 2.0])])
def test_weights_of_the_wrong_size_are_rejected(bad):
    with pytest.raises(ValueError, match="diagonal entries"):
        fresh(InputBounds.none(1), **bad)
