import numpy as np
import pytest

from bench.qp import QP, setup
from bench.qp.hildreth import HildrethWorkspace, hildreth_dual, solve_qp
from tests.conftest import active_set_reference, random_qp


def _qpsolvers_backends():
    qpsolvers = pytest.importorskip("qpsolvers")
    return [s for s in ("proxqp", "osqp", "quadprog", "daqp", "clarabel", "piqp")
            if s in qpsolvers.available_solvers]


@pytest.mark.parametrize("active", ["none", "some", "all"])
@pytest.mark.parametrize("seed", range(8))
def test_hildreth_matches_enumerated_active_set(active, seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 7))
    m = n if active == "all" else int(rng.integers(1, 7))
    P, q, G, h = random_qp(rng, n, m, active)
    x_ref, lam_ref = active_set_reference(P, q, G, h)
    res = solve_qp(QP(P, q, G, h), max_iter=20000, tol=1e-14)
    assert res.converged
    np.testing.assert_allclose(res.x, x_ref, atol=1e-7, rtol=1e-7)
    np.testing.assert_allclose(res.lam, lam_ref, atol=1e-6, rtol=1e-6)
    n_active = int(np.sum(lam_ref > 1e-9))
    if active == "none":
        assert n_active == 0 and res.iterations == 1
    if active == "all":
        assert n_active == m


@pytest.mark.parametrize("backend", _qpsolvers_backends())
def test_hildreth_matches_second_solver(backend):
    import qpsolvers

    rng = np.random.default_rng(42)
    for _ in range(10):
        P, q, G, h = random_qp(rng, 5, 4, "some")
        ref = qpsolvers.solve_qp(P, q, G, h, solver=backend, eps_abs=1e-10, eps_rel=0,
                                 verbose=False) if backend in ("osqp", "proxqp") else \
            qpsolvers.solve_qp(P, q, G, h, solver=backend)
        res = solve_qp(QP(P, q, G, h), max_iter=20000, tol=1e-14)
        np.testing.assert_allclose(res.x, ref, atol=1e-6)


def test_factor_gives_same_answer_as_cholesky():
    rng = np.random.default_rng(3)
    P, q, G, h = random_qp(rng, 5, 3, "some")
    R = np.linalg.cholesky(P).T
    a = HildrethWorkspace(P, G, R, max_iter=5000, tol=1e-14).solve(q, h)
    b = HildrethWorkspace(P, G, None, max_iter=5000, tol=1e-14).solve(q, h)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)


def test_infeasible_stops_at_cap_without_raising():
    # x <= -1 and -x <= -1 (x >= 1): no feasible point, the dual is unbounded
    P, q = np.eye(1), np.zeros(1)
    G, h = np.array([[1.0], [-1.0]]), np.array([-1.0, -1.0])
    res = solve_qp(QP(P, q, G, h), max_iter=50)
    assert not res.converged and res.iterations == 50 and res.status == "max_iter"
    assert res.primal_residual(G, h) > 0.5


def test_iteration_cap_and_tolerance_are_respected():
    rng = np.random.default_rng(7)
    P, q, G, h = random_qp(rng, 6, 6, "all")
    capped = solve_qp(QP(P, q, G, h), max_iter=2, tol=1e-14)
    assert capped.iterations == 2
    loose = solve_qp(QP(P, q, G, h), max_iter=10000, tol=1e-3)
    tight = solve_qp(QP(P, q, G, h), max_iter=10000, tol=1e-13)
    assert loose.converged and tight.converged and loose.iterations <= tight.iterations


def test_dual_sweep_is_the_papers_update():
    # one sweep of Eqs. (37-38) by hand on a 2 x 2 dual
    H = [[2.0, 0.5], [0.5, 1.0]]
    K = [-1.0, -2.0]
    lam, it, _ = hildreth_dual(H, K, max_iter=1)
    l1 = max(0.0, -(K[0] + 0.0) / H[0][0])
    l2 = max(0.0, -(K[1] + H[1][0] * l1) / H[1][1])
    assert lam == pytest.approx([l1, l2]) and it == 1


def test_setup_rejects_unknown_option():
    with pytest.raises(TypeError, match="max_iters"):
        setup("hildreth", np.eye(2), np.zeros((0, 2)), max_iters=3)


@pytest.mark.parametrize("impl", ["python", "auto"])
def test_new_rows_and_a_given_unconstrained_optimum_give_the_reference(impl):
    # one workspace through changing rows (the MIMO v-bounds), solved with the caller's
    # unconstrained optimum as an MPC passes it: each answer is the enumerated one
    rng = np.random.default_rng(7)
    P, q, _, _ = random_qp(rng, 5, 3, "none")
    ws = HildrethWorkspace(P, np.zeros((3, 5)), max_iter=20000, tol=1e-14, impl=impl)
    x_unc = -np.linalg.solve(P, q)
    for slack in ([-0.5, 0.7, 0.9], [0.5, 0.7, 0.9], [-0.3, -0.2, 0.4], [0.2, -0.6, 0.1]):
        G = rng.standard_normal((3, 5))
        h = G @ x_unc + np.array(slack)
        ws.set_rows(G)
        res = ws.solve(q, h, x_unc=x_unc)
        x_ref, _ = active_set_reference(P, q, G, h)
        np.testing.assert_allclose(res.x, x_ref, atol=1e-7, rtol=1e-7)
        assert res.converged and (res.iterations == 1) == (min(slack) > 0)


def test_the_compiled_solve_is_compiled_before_a_controller_is_timed():
    # the first constrained sample of a run timed numba's compiler (1.5 s on a fresh
    # install, in compute_time_s); the warm-up compiles the signature the workspace uses
    import subprocess
    import sys

    code = """
import numpy as np
from bench.qp import hildreth
solve = hildreth._compiled()
warmed = list(solve.signatures)
ws = hildreth.HildrethWorkspace(np.array([[4.0, 1.0], [1.0, 3.0]]), np.array([[1.0, 1.0]]))
ws.solve(np.array([-8.0, -8.0]), np.array([1.0]))
ws.solve(np.array([-8.0, -8.0]), np.array([1.0]), np.array([1.8, 2.1]))
assert warmed and list(solve.signatures) == warmed, (warmed, solve.signatures)
"""
    pytest.importorskip("numba")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
