"""MPC-FL with ``target = "reachable"`` (issue 17, item 1): the steady-state target nearest
the reference that the bounds can hold at rest, against its closed form on the joint
(``M g L sin y_s = (1 - 2 margin) u_max``), and what the paper's Case B then does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import engine
from bench.controllers.base import InputBounds
from bench.controllers.mpc_fl import MpcFl, MpcFlParams
from bench.controllers.target import reachable
from bench.plants import FlexJoint, TwoLink
from tests.conftest import ROOT, assert_one_line, case_b_with


@pytest.mark.parametrize("bound", [4.5, 1.8, 0.56])
@pytest.mark.parametrize("margin", [0.0, 0.05, 0.2])
def test_the_joints_target_is_its_closed_form(bound, margin):
    plant = FlexJoint()
    y_s = reachable(plant, [0.6], InputBounds((-bound,), (bound,)), margin)
    mgl = plant.params.M * plant.params.g * plant.params.L
    assert math.isclose(float(y_s[0]), math.asin((1 - 2 * margin) * bound / mgl),
                        rel_tol=1e-8)
    # a reference the bounds hold is its own target; the arm (no gravity) holds any
    assert reachable(plant, [0.1], InputBounds((-4.5,), (4.5,)), margin)[0] == 0.1
    np.testing.assert_array_equal(
        reachable(TwoLink(), [1.0, -2.0], InputBounds((-0.1,) * 2, (0.1,) * 2), margin),
        [1.0, -2.0])


def test_case_b_at_4_5_holds_its_target_without_swinging_over():
    """100 s at +-4.5 (Table 4's first row): the paper's MPC-FL swings over the top (q1 to
    about 9.7 rad); tracking the target it settles there, |q1| < pi/2 throughout. Compiled
    and Python engines agree."""
    plant, bounds = FlexJoint(), InputBounds((-4.5,), (4.5,))
    runs = {}
    for target in ("reference", "reachable"):
        ctrl = MpcFl(MpcFlParams(target=target), qp_options={"max_iter": 38, "tol": 1e-10})
        runs[target] = engine.run(plant, ctrl, bounds, [0.6], 0.01, 100.0, 0.0025, "v",
                                  switch_step=0.000625)
    plain, aimed = runs["reference"], runs["reachable"]
    assert np.abs(plain.y[:, 0]).max() > math.pi  # it goes over the top
    assert np.abs(aimed.y[:, 0]).max() < math.pi / 2
    y_s = math.asin(0.9 * 4.5 / 9.81)
    assert abs(aimed.y[-1, 0] - y_s) < 1e-6 and np.abs(aimed.u).max() <= 4.5 + 1e-9
    ctrl = MpcFl(MpcFlParams(target="reachable"), qp_options={"max_iter": 38, "tol": 1e-10})
    short = engine.run(plant, ctrl, bounds, [0.6], 0.01, 5.0, 0.0025, "v",
                       switch_step=0.000625, engine="python")
    np.testing.assert_allclose(short.y, aimed.y[: len(short.y)], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("line, word", [
    ('target = "nearest"', "controller[0].target: expected 'reference' or 'reachable'"),
    ("target_margin = 0.7", "controller[0].target_margin: expected a share"),
])
def test_a_bad_target_is_one_line(tmp_path, line, word):
    assert_one_line(case_b_with(tmp_path, line), tmp_path, word)


@pytest.mark.parametrize("unused, used, other", [
    ('target = "reference"\ntarget_margin = 0.3', 'target = "reachable"',
     'target = "reachable"\ntarget_margin = 0.1'),
    ("constraint_points = 1\nconstraint_spacing = 3.0", "constraint_points = 3",
     "constraint_points = 3\nconstraint_spacing = 0.2"),
    ('observer = "none"\nobserver_bandwidth = 10.0\nobserver_order = 2', 'observer = "eso"',
     'observer = "eso"\nobserver_bandwidth = 20.0'),
])
def test_the_run_key_has_a_later_setting_only_when_it_is_used(tmp_path, unused, used, other):
    """Runs of the paper's MPC-FL keep the keys they had before ``target`` and
    ``constraint_points`` existed (the committed results name them; ``sweep.LATER``): at
    their defaults neither they nor the settings they bring are in the key; used, both are."""
    from bench import config
    from bench.experiments import plan_runs

    base = (ROOT / "configs" / "flexjoint_caseB.toml").read_text().replace(
        'output = "results/flexjoint_caseB"', f'output = "{(tmp_path / "o").as_posix()}"')

    def keys(line):
        path = tmp_path / "k.toml"
        path.write_text(base.replace('R = 1.0             # r = 1', f'R = 1.0\n{line}', 1))
        return [s.key for _, s in plan_runs(config.load(path)) if s.controller.name == "mpc_fl"]

    plain = keys("")
    assert keys(unused) == plain
    with_it = keys(used)
    assert not set(with_it) & set(plain)
    assert not set(keys(other)) & set(with_it)


@pytest.mark.parametrize("name", ["lqt_fl", "mpc_jl"])
def test_lqt_fl_and_mpc_jl_track_the_target_too(name):
    """Case B at +-1.8 for 100 s: each ends at the target, within the bounds; the Python
    engine's first 5 s are the compiled run's. Without it neither ends there. (LQT-FL in
    its error form: the integral form winds up under saturation with or without a target,
    docs/controllers.md.)"""
    from bench import registry

    plant, bounds = FlexJoint(), InputBounds((-1.8,), (1.8,))
    cls = registry.get("controller", name)
    extra = {"form": "error"} if name == "lqt_fl" else {}
    y_s = math.asin(0.9 * 1.8 / 9.81)
    runs = {}
    for kind, t_final in (("compiled", 100.0), ("python", 5.0)):
        ctrl = cls(cls.Params(target="reachable", **extra))
        runs[kind] = engine.run(plant, ctrl, bounds, [0.6], 0.01, t_final, 0.0025, "v",
                                switch_step=0.000625, engine=kind)
    full = runs["compiled"]
    assert np.abs(full.u).max() <= 1.8 + 1e-9 and abs(full.y[-1, 0] - y_s) < 1e-3
    np.testing.assert_allclose(runs["python"].y, full.y[: len(runs["python"].y)], rtol=1e-9,
                               atol=1e-9)
    plain = engine.run(plant, cls(cls.Params(**extra)), bounds, [0.6], 0.01, 100.0, 0.0025,
                       "v", switch_step=0.000625)
    assert abs(plain.y[-1, 0] - y_s) > 1e-2


def test_an_infinite_bound_keeps_nothing_free_and_holds_any_reference():
    """No bounds (the default level), or one side only: the infinite side is not shrunk
    (margin * inf made the shrunk bound NaN, and every such run failed)."""
    from bench.controllers.target import admissible

    inf = math.inf
    plant = FlexJoint()
    assert reachable(plant, [0.6], InputBounds((-inf,), (inf,)), 0.05)[0] == 0.6
    assert admissible([1e6], InputBounds((-inf,), (inf,)), 0.3)
    assert admissible([-1e6], InputBounds((-inf,), (4.5,)), 0.05)
    assert not admissible([4.4], InputBounds((-inf,), (4.5,)), 0.05)  # 4.5 - 0.05 * 4.5
    assert admissible([4.2], InputBounds((-inf,), (4.5,)), 0.05)
    y_s = reachable(plant, [0.6], InputBounds((0.0,), (4.5,)), 0.0)  # from u = 0: lo is 0
    assert math.isclose(float(y_s[0]), math.asin(4.5 / 9.81), rel_tol=1e-8)
