"""The plants written once, symbolically: what bench.symbolic derives from Eq. (42) and
Eqs. (47-48) against what the plants' methods write by hand, at 1,000 random states."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from bench import symbolic
from bench.plants import FlexJoint, TwoLink, TwoLinkParams

PLANTS = {"flexjoint": FlexJoint(), "twolink": TwoLink(),
          "twolink textbook": TwoLink(TwoLinkParams(coriolis="textbook"))}


@pytest.fixture(scope="module", params=list(PLANTS))
def derived(request):
    plant = PLANTS[request.param]
    model = plant.symbolic_model()
    return plant, model, symbolic.derive(model)


def states(n=1000, seed=7):
    rng = np.random.default_rng(seed)
    return rng.uniform([-3, -3, -3, -3], [3, 3, 3, 3], size=(n, 4))


def test_the_relative_degrees_z_alpha_and_beta_are_the_hand_written_ones(derived):
    plant, model, d = derived
    assert d.relative_degrees == plant.relative_degrees
    z, alpha, beta = (symbolic.numeric(e, model) for e in
                      (sp.Matrix(d.z), d.alpha, d.beta))
    for x in states():
        a_hand, b_hand = plant.linearizing_law(x)
        np.testing.assert_allclose(np.ravel(z(x)), plant.fl_state(x), rtol=1e-10, atol=1e-10)
        scale = max(1.0, np.abs(a_hand).max())
        np.testing.assert_allclose(np.ravel(alpha(x)), a_hand, rtol=1e-10, atol=1e-10 * scale)
        np.testing.assert_allclose(np.asarray(beta(x), float), b_hand, rtol=1e-10,
                                   atol=1e-12)


def test_the_jacobian_is_the_dynamics_derivative_and_at_rest_the_sdc_matrix(derived):
    plant, model, d = derived
    jx = symbolic.numeric(d.jacobian_x.subs({u: 0 for u in model.inputs}), model)
    eps = 1e-6
    for x in states(50):
        num = np.column_stack([(np.subtract(plant.dynamics(0, x + eps * e, [0.0] * plant.n_u),
                                            plant.dynamics(0, x - eps * e, [0.0] * plant.n_u)))
                               / (2 * eps) for e in np.eye(4)])
        np.testing.assert_allclose(np.asarray(jx(x), float), num, rtol=1e-6, atol=1e-6)
    for r in np.linspace(-1.0, 1.0, 5):  # at an equilibrium, A of the SDC is the Jacobian
        x_e, u_e = plant.equilibrium(np.full(plant.n_y, r))
        A, _ = plant.sdc_error(x_e, x_e, u_e)
        jeq = symbolic.numeric(d.jacobian_x.subs(dict(zip(model.inputs, u_e))), model)
        np.testing.assert_allclose(np.asarray(jeq(x_e), float), A, rtol=1e-10, atol=1e-10)


def test_the_line_integral_sdc_is_exact_on_the_joint():
    """``f(x, u_e) - f(x_e, u_e) = A(x) (x - x_e)`` at random states, A in closed form."""
    plant = PLANTS["flexjoint"]
    model = plant.symbolic_model()
    x_e, u_e = plant.equilibrium([0.6])
    A = symbolic.numeric(symbolic.sdc(model, x_e, u_e), model)
    assert not symbolic.sdc(model, x_e, u_e).has(sp.Integral)  # integrated in closed form
    for x in states(200):
        lhs = np.subtract(plant.dynamics(0, x, u_e), plant.dynamics(0, x_e, u_e))
        np.testing.assert_allclose(np.asarray(A(x), float) @ (x - x_e), lhs, rtol=1e-10,
                                   atol=1e-10)


x1, x2, u1, u2 = sp.symbols("x1 x2 u1 u2", real=True)


@pytest.mark.parametrize("model, word", [
    (symbolic.SymbolicModel((x1, x2), (u1,), (x2, u1), (x2,)), "internal dynamics"),
    (symbolic.SymbolicModel((x1, x2), (u1,), (x1, u1), (x1,)), "has no relative degree"),
    (symbolic.SymbolicModel((x1, x2), (u1, u2), (u1 + u2, 2 * u1 + 2 * u2), (x1, x2)),
     "singular"),
    (symbolic.SymbolicModel((x1, x2), (u1,), (x2, u1**2), (x1,)), "not affine"),
])
def test_what_cannot_be_linearized_is_one_line_saying_why(model, word):
    with pytest.raises(symbolic.DerivationError) as err:
        symbolic.derive(model)
    assert word in str(err.value) and "\n" not in str(err.value)
