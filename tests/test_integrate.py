"""The fixed-step integrator against solve_ivp at rtol = 1e-10, over whole 100 s runs."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bench.controllers import InputBounds, MpcFl
from bench.integrate import rk4, substeps
from bench.plants import FlexJoint
from bench.simulate import simulate


def _reference(f_of_k, t, x0):
    x, X = np.array(x0, float), [np.array(x0, float)]
    for k in range(len(t) - 1):
        s = solve_ivp(f_of_k(k), (t[k], t[k + 1]), x, method="DOP853", rtol=1e-10, atol=1e-12)
        x = s.y[:, -1]
        X.append(x)
    return np.array(X)


@pytest.fixture(scope="module")
def case_a_run():
    return simulate(FlexJoint(), MpcFl(), InputBounds.none(1), [0.6], 0.01, 100.0, 0.0025, "v")


def test_closed_loop_with_fl_law_inside_matches_solve_ivp(case_a_run):
    p, tr = FlexJoint(), case_a_run
    ref = _reference(lambda k: (lambda t, x: p.dynamics(t, x, p.fl_input(x, tr.v[k]))),
                     tr.t, tr.x[0])
    assert np.abs(tr.x[:, 0] - ref[:, 0]).max() < 1e-6
    assert np.abs(tr.x - ref).max() < 1e-6


def test_held_torque_matches_solve_ivp(case_a_run):
    # the recorded torque plus a 3 rad/s excitation of the spring, held over each interval
    p, tr = FlexJoint(), case_a_run
    U = tr.u[:, 0] + 0.3 * np.sin(3.0 * tr.t[:-1])
    ref = _reference(lambda k: (lambda t, x: p.dynamics(t, x, (U[k],))), tr.t, tr.x[0])
    x, X = list(tr.x[0]), [list(tr.x[0])]
    for k in range(len(U)):
        x = rk4(lambda t, xx, u=(U[k],): p.dynamics(t, xx, u), tr.t[k], x, 0.01,
                substeps(0.01, 0.0025))
        X.append(x)
    X = np.array(X)
    assert np.abs(X[:, 0] - ref[:, 0]).max() < 1e-6
    # and fourth order: halving the step divides the error by about 16
    x1, x2 = list(tr.x[0]), list(tr.x[0])
    for k in range(500):
        def f(t, xx, u=(U[k],)):
            return p.dynamics(t, xx, u)

        x1 = rk4(f, tr.t[k], x1, 0.01, 1)
        x2 = rk4(f, tr.t[k], x2, 0.01, 2)
    e1, e2 = abs(x1[0] - ref[500, 0]), abs(x2[0] - ref[500, 0])
    assert 8 < e1 / e2 < 32


def test_rk4_is_exact_for_cubic_polynomials():
    x = rk4(lambda t, x: [3 * t * t], 0.0, [0.0], 2.0, 1)
    assert x[0] == pytest.approx(8.0, rel=1e-14)


@pytest.mark.parametrize("dt,max_step,n", [(0.01, 0.0025, 4), (0.01, 0.01, 1), (0.005, 0.0025, 2),
                                            (0.001, 0.0025, 1), (0.01, 0.003, 4)])
def test_substeps(dt, max_step, n):
    assert substeps(dt, max_step) == n
    assert dt / n <= max_step * (1 + 1e-9) or n == 1 and math.isclose(dt, max_step)


def test_arm_with_one_rk4_step_per_interval_matches_solve_ivp():
    # the arm configs use max_step = dt: SDRE on Case D's tightest level, whose torque sits
    # on joint 2's bound, integrated with the recorded torque held over each interval
    from bench.controllers import Sdre
    from bench.plants import TwoLink

    p = TwoLink()
    tr = simulate(p, Sdre(), InputBounds((-1.5, -0.3), (1.5, 0.3)), [0.5, 0.5], 0.01, 5.0,
                  0.01, "v")
    assert np.isclose(np.abs(tr.u[:, 1]).max(), 0.3)  # the bound is reached
    ref = _reference(lambda k: (lambda t, x: p.dynamics(t, x, tr.u[k])), tr.t, tr.x[0])
    assert np.abs(tr.x - ref).max() < 1e-8  # measured 1.5e-10 (6e-13 with max_step 0.0025)


def test_clip_aware_steps_match_uniform_fine_steps():
    # LQT-FL on the textbook arm at +-1.5/+-0.3 clips hard: one step on the unclipped
    # intervals (where the FL right-hand side is (theta', v) and RK4 exact) and four on
    # the clipped ones gives what four everywhere gives, and one everywhere does not
    from bench.controllers import LqtFl
    from bench.plants import TwoLink, TwoLinkParams

    def run(max_step, clip_step=None):
        return simulate(TwoLink(TwoLinkParams(coriolis="textbook")), LqtFl(),
                        InputBounds((-1.5, -0.3), (1.5, 0.3)), [0.5, 0.5], 0.01, 20.0,
                        max_step, "v", clip_step)

    fine, aware, coarse = run(0.0025), run(0.01, 0.0025), run(0.01)
    assert fine.clip_share.max() > 0  # the law is clipped
    assert np.abs(aware.x - fine.x).max() < 1e-6
    assert np.abs(coarse.x - fine.x).max() > 1e3 * np.abs(aware.x - fine.x).max()


def test_switch_aware_steps_match_uniform_fine_steps_on_the_joint():
    # MPC-FL at Case B's +-1.9: the law sits on the bound for long stretches (a smooth
    # right-hand side, the torque held there) and moves onto or off it inside some
    # intervals (a kink). Fine steps only where it moves (switch_step) give what fine steps
    # everywhere give; four everywhere, kinks included, do not.
    from bench.controllers import MpcFl
    from bench.plants import FlexJoint

    def run(max_step, clip_step=None, switch_step=None):
        return simulate(FlexJoint(), MpcFl(), InputBounds((-1.9,), (1.9,)), [0.6], 0.01,
                        10.0, max_step, "v", clip_step, switch_step=switch_step)

    fine, aware, coarse = run(0.000625), run(0.0025, None, 0.000625), run(0.0025)
    on = fine.bound_share > 0
    assert on.mean() > 0.1 and (on & (fine.bound_share < 1)).mean() > 0.01
    err = np.abs(aware.x - fine.x).max()
    assert err < 1e-6  # measured 2.0e-7
    assert np.abs(coarse.x - fine.x).max() > 300 * err  # measured 3.0e-4


@pytest.mark.parametrize("m", [1, 2, 4, 7])
def test_written_out_rk4_equals_the_loop_to_the_last_bit(m):
    from bench.integrate import rk4_loop

    def f(t, x):
        return tuple(math.sin(t + i) - 0.3 * x[i] * x[(i + 1) % m] for i in range(m))

    x0 = [0.1 * (i + 1) for i in range(m)]
    for n in (1, 3, 4):
        assert rk4(f, 0.2, x0, 0.01, n) == rk4_loop(f, 0.2, x0, 0.01, n)


def test_switch_aware_steps_refine_only_where_the_law_moves_onto_or_off_a_bound():
    # the cost side of the test above: counted right-hand-side evaluations
    from bench.controllers import MpcFl
    from bench.plants import FlexJoint

    class Counted(FlexJoint):
        calls = 0

        def dynamics(self, t, x, u):
            Counted.calls += 1
            return super().dynamics(t, x, u)

    def evaluations(max_step, clip_step=None, switch_step=None):
        Counted.calls = 0
        simulate(Counted(), MpcFl(), InputBounds((-1.9,), (1.9,)), [0.6], 0.01, 10.0,
                 max_step, "v", clip_step, switch_step=switch_step)
        return Counted.calls

    coarse = evaluations(0.0025)
    touched = evaluations(0.0025, 0.000625)  # fine on every interval that reaches a bound
    switched = evaluations(0.0025, None, 0.000625)
    fine = evaluations(0.000625)
    assert coarse < switched < touched < fine
    assert switched - coarse < 0.5 * (touched - coarse)  # measured 0.23


def test_inner_loop_tells_a_kink_from_a_bound_held_throughout():
    from bench.simulate import _InnerLoop

    class Direct:  # u = v + x[:2]: the stages move the law through x
        n_u = 2

        def fl_input(self, x, v):
            return (v[0] + x[0], v[1] + x[1])

        def dynamics(self, t, x, u):
            return (0.0,) * len(x)

    # input 0 within [-1, 1]; input 1 bounded above only, by 0.5
    inner = _InnerLoop(Direct(), InputBounds((-1.0, -math.inf), (1.0, 0.5)), Direct().fl_input)

    def stages(v, xs):
        inner.v = v
        inner.reset_stats()
        for x0, x1 in xs:
            inner.rhs(0.0, (x0, x1))
        return inner.touched(), inner.switched()

    assert stages((0.0, 0.0), [(0.1, 0.0), (-0.2, 0.3)]) == (False, False)  # inside
    assert stages((2.0, 0.0), [(0.0, 0.0), (0.5, 0.0)]) == (True, False)  # on u_max throughout
    assert inner.n_clip == [2, 0] and inner.hi[0] == 1.0 and inner.law_hi[0] == 2.5
    assert stages((0.0, 0.0), [(2.0, 0.0), (-2.0, 0.0)]) == (True, True)  # upper to lower
    assert stages((0.0, 0.0), [(0.0, 0.0), (0.0, 0.7)]) == (True, True)  # input 1 onto 0.5
    assert stages((0.0, -1e9), [(0.0, 0.0), (0.0, -5.0)]) == (False, False)  # no lower bound
    assert stages((1.0, 0.0), [(0.0, 0.0), (0.0, 0.0)]) == (True, False)  # exactly on it
    assert inner.n_clip == [0, 0]
