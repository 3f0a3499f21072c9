"""The Takagi-Sugeno model bench.sector derives by the sector nonlinearity: the joint's is
its hand-written one (bench.plants.flexjoint.FlexJoint.ts_model), and wherever the premises
hold, A(x) x + B(x) u is the plant's own f(x, u); what has none is one line saying why."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

from bench import sector
from bench.errors import DerivationError
from bench.plants import FlexJoint, TwoLink, TwoLinkParams


def derived(plant, premise_range):
    model = plant.symbolic_model()
    return sector.ts_model(model, {str(k): v for k, v in model.params.items()}, premise_range)


@pytest.mark.parametrize("premise_range", [math.pi, 1.0])
def test_the_joints_model_is_the_hand_written_one(premise_range):
    plant = FlexJoint()
    ts, hand = derived(plant, premise_range), plant.ts_model(premise_range)
    assert len(ts.A) == 2  # one premise, sin(q1)/q1: two rules
    rng = np.random.default_rng(11)
    for x in rng.uniform(-1.5 * premise_range, 1.5 * premise_range, size=(1000, 4)):
        for got, want in zip(ts.blend(x), hand.blend(x)):  # also beyond the range: clipped
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("plant", [FlexJoint(), TwoLink(),
                                   TwoLink(TwoLinkParams(coriolis="textbook", m2=0.8))],
                         ids=["flexjoint", "twolink", "twolink textbook"])
def test_the_blend_is_the_plant_itself_inside_the_region(plant):
    """x' = A(x) x + B(x) u at random states of the box, against the hand-written dynamics
    (the arm's own model is not exact: its M^-1 is taken at the premise box's corners)."""
    r = 2.0
    ts = derived(plant, r)
    rng = np.random.default_rng(5)
    for _ in range(300):
        x, u = rng.uniform(-r, r, plant.n_x), rng.uniform(-5, 5, plant.n_u)
        A, B, C = ts.blend(x)
        np.testing.assert_allclose(A @ x + B @ u, plant.dynamics(0.0, x, u), rtol=1e-10,
                                   atol=1e-10)
        np.testing.assert_allclose(C @ x, plant.output(x), atol=1e-15)
        assert math.isclose(sum(ts.memberships(x)), 1.0, rel_tol=1e-12)


s1, s2, v = sp.symbols("s1 s2 v", real=True)
k = sp.Symbol("k", positive=True)


def model(f, h=(s1,), states=(s1, s2)):
    from bench.symbolic import SymbolicModel

    return SymbolicModel(states, (v,), tuple(f), tuple(h), {k: 2.0})


@pytest.mark.parametrize("m, word", [
    (model([s2, k * 9.81 - s1 + v]), "f(0, 0) = [0.0, 19.62] is not zero"),
    (model([s2, v**2 - s1]), "not affine in the inputs"),
    (model([s2, v - s1], h=(s1**2,)), "output is not linear"),
    (model([s2, v - sp.log(s1**2)]), "f(0, 0) is not defined"),
    (model([s2, v / s1 - s1]), "is not finite on the region"),
])
def test_what_has_no_model_is_one_line_saying_why(m, word):
    with pytest.raises(DerivationError) as err:
        sector.ts_model(m, {"k": 2.0}, 2.0)
    assert word in str(err.value) and "\n" not in str(err.value)


def test_more_premises_than_the_cap_are_refused_and_the_cap_holds():
    xs = sp.symbols(f"x0:{sector.MAX_PREMISES + 1}", real=True)
    from bench.symbolic import SymbolicModel

    def chain(n):  # x_i' = sin(x_i) + x_(i+1), the last one's + v: n premises
        f = [sp.sin(xs[i]) + (xs[i + 1] if i < n - 1 else v) for i in range(n)]
        return SymbolicModel(xs[:n], (v,), tuple(f), (xs[0],), {})

    assert len(sector.ts_model(chain(3), {}, 1.0).A) == 8
    with pytest.raises(DerivationError, match=f"{sector.MAX_PREMISES + 1} premise variables"):
        sector.ts_model(chain(sector.MAX_PREMISES + 1), {}, 1.0)
    with pytest.raises(ValueError):
        sector.ts_model(chain(2), {}, -1.0)


def test_a_range_too_wide_for_the_quadrature_is_refused_and_a_wide_one_is_exact():
    """sin(q)/q is the premise: its least value, -0.2172 at q = 4.49, was missed on a grid of
    21 points for a range of 70, and its integral along s q is not resolved for q ~ 100."""
    q, w = sp.symbols("q w", real=True)
    m = model([w, v - 0.1 * w - 19.62 * sp.sin(q)], states=(q, w))
    ts = sector.ts_model(m, {"k": 2.0}, 70.0)
    for x in np.random.default_rng(2).uniform(-70, 70, size=(300, 2)):
        A, B, _ = ts.blend(x)
        np.testing.assert_allclose(A @ x + B @ [1.0], [x[1], 1.0 - 0.1 * x[1] - 19.62 *
                                                       np.sin(x[0])], rtol=1e-9, atol=1e-9)
    with pytest.raises(DerivationError, match="too wide for its quadrature"):
        sector.ts_model(m, {"k": 2.0}, 100.0)
