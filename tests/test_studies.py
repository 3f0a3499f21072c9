import dataclasses

import numpy as np

from bench import config as cfg_mod
from bench.controllers import InputBounds, MpcFl
from bench.plants import FlexJoint
from bench.simulate import simulate
from bench.studies import hold, speed
from tests.conftest import CONFIGS


def test_chain_drift_is_zero_with_v_held_and_not_with_u_held():
    p = FlexJoint()
    tr_v = simulate(p, MpcFl(), InputBounds.none(1), [0.6], 0.01, 5.0, 0.0025, "v")
    tr_u = simulate(p, MpcFl(), InputBounds.none(1), [0.6], 0.01, 5.0, 0.0025, "u")
    assert hold.chain_drift(tr_v, p, 0.01) < 1e-9
    assert hold.chain_drift(tr_u, p, 0.01) > 1e-3


def test_speed_and_hold_study_measure_what_they_say():
    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseB.toml")
    cfg = dataclasses.replace(cfg, t_final=0.5, levels=cfg.levels[:1])
    s = speed.speed(cfg, cfg.levels[0], repeats=1)
    assert s["samples"] == 50 and 0 <= s["active_share"] <= 1 and s["timer_floor_us"] > 0
    for e in ("compiled", "python"):
        d = s[e]
        assert d["step_qp_us"] > 0 and d["step_closed_form_us"] > 0 and d["run_wall_s"] > 0
        assert d["compile_s"] >= 0 if e == "compiled" else np.isnan(d["compile_s"])
    rows = hold.hold_study(cfg, dts=(0.01,))
    assert [(r["dt"], r["fl_hold"]) for r in rows] == [(0.01, "u"), (0.01, "v")]
    assert rows[1]["chain_drift"] < rows[0]["chain_drift"]
    assert np.isfinite(rows[1]["rmse"])


def test_hold_study_statuses_are_those_of_bench_run():
    # 0.5 s of Case B: MPC-FL has not reached 90 % of 0.6 rad, which bench run calls
    # "not tracking"; the hold study said "ok"
    from bench import experiments

    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseB.toml")
    cfg = dataclasses.replace(cfg, t_final=0.5, levels=cfg.levels[:1])
    rows = hold.hold_study(cfg, dts=(0.01,))
    (c, spec), *_ = [p for p in experiments.plan_runs(cfg) if p[1].controller.name == "mpc_fl"]
    run = experiments.run_one(c, spec)
    assert run.status.startswith("not tracking: ")
    assert [r["status"] for r in rows if r["fl_hold"] == cfg.fl_hold] == [run.status]
    assert all(r["status"].startswith("not tracking: ") for r in rows)


def test_hold_study_takes_the_worst_status_of_the_outputs_and_refuses_a_sweep(tmp_path):
    # the arm's theta2 did not track while hold-study read theta1 alone (ok: no step); a
    # sweep's points were not run, the base config's settings were (a point bench run
    # never runs)
    import pytest

    from bench.errors import ConfigError

    cfg = cfg_mod.load(CONFIGS / "twolink_caseC.toml")
    cfg = dataclasses.replace(cfg, t_final=0.5, x0=(0.5, 0.0, 0.0, 0.0), reference=(0.5, 3.0))
    (row,) = [r for r in hold.hold_study(cfg, dts=(0.01,), holds=("v",))]
    assert row["status"].startswith("not tracking: ")  # theta2 does not track; theta1 is ok
    sweep = tmp_path / "s.toml"
    sweep.write_text((CONFIGS / "flexjoint_caseA.toml").read_text() +
                     '\n[sweep]\ngrid = { "mpc_fl.p" = [0.3] }\n')
    with pytest.raises(ConfigError, match="a config without \\[sweep\\]"):
        hold.check_hold_study(cfg_mod.load(sweep), (0.01,))
