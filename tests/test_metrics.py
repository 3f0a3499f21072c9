import math

import control
import numpy as np
import pytest

from bench.metrics import output_metrics, overshoot, rise_time, rmse, settling_time


def first_order(tau=2.0, r=0.6, T=40.0, dt=1e-3):
    t = np.arange(0, T + dt / 2, dt)
    return t, r * (1 - np.exp(-t / tau))


def second_order(zeta=0.3, wn=1.5, r=0.6, T=40.0, dt=1e-3):
    t = np.arange(0, T + dt / 2, dt)
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    y = r * (1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta**2))
    return t, y


def test_first_order_rise_and_settling_are_analytic():
    tau, r = 2.0, 0.6
    t, y = first_order(tau, r)
    assert rise_time(t, y, r).value == pytest.approx(tau * math.log(9), abs=1e-6)
    assert settling_time(t, y, r, 0.02).value == pytest.approx(tau * math.log(50), abs=1e-6)
    assert settling_time(t, y, r, 0.05).value == pytest.approx(tau * math.log(20), abs=1e-6)
    assert overshoot(y, r) == 0.0


def test_first_order_rmse_is_analytic():
    tau, r, T = 2.0, 0.6, 40.0
    t, y = first_order(tau, r, T, dt=1e-4)
    exact = math.sqrt(r**2 * tau / 2 * (1 - math.exp(-2 * T / tau)) / T)
    assert rmse(y, r) == pytest.approx(exact, rel=1e-3)


def test_second_order_overshoot_is_analytic_in_the_outputs_unit():
    zeta, r = 0.3, 0.6
    t, y = second_order(zeta, r=r)
    expected = r * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert overshoot(y, r) == pytest.approx(expected, rel=1e-5)


def test_negative_step():
    t, y = first_order(2.0, -0.6)
    assert rise_time(t, y, -0.6).value == pytest.approx(2 * math.log(9), abs=1e-6)
    t2, y2 = second_order(0.3, r=-0.6)
    assert overshoot(y2, -0.6) == pytest.approx(0.6 * math.exp(-0.3 * math.pi / math.sqrt(0.91)),
                                                rel=1e-5)


@pytest.mark.parametrize("shape", ["first", "second"])
def test_agrees_with_control_step_info(shape):
    t, y = first_order() if shape == "first" else second_order()
    info = control.step_info(y, t, yfinal=0.6, SettlingTimeThreshold=0.02)
    dt = t[1] - t[0]
    # step_info takes the first sample past each level; we interpolate between samples
    assert rise_time(t, y, 0.6).value == pytest.approx(info["RiseTime"], abs=2 * dt)
    assert settling_time(t, y, 0.6).value == pytest.approx(info["SettlingTime"], abs=2 * dt)
    assert overshoot(y, 0.6) == pytest.approx(info["Overshoot"] / 100 * 0.6, rel=1e-6)


def test_missing_metrics_are_nan_with_a_reason_never_zero():
    t = np.linspace(0, 10, 1001)
    y = 0.5 * (1 - np.exp(-t))  # stalls at 83 % of 0.6
    rt, st = rise_time(t, y, 0.6), settling_time(t, y, 0.6)
    assert math.isnan(rt.value) and "90%" in rt.reason
    assert math.isnan(st.value) and "band" in st.reason
    m = output_metrics(t, y, 0.6, np.zeros(1000), np.ones(1000), np.zeros(1000),
                       np.full(1000, 1e-5))
    assert math.isnan(m["rise_time_s"]) and len(m["reasons"]) == 2
    assert m["u_min"] == 0 and m["u_max"] == 1 and m["compute_time_s"] == pytest.approx(1e-2)
    assert m["compute_per_step_us"] == pytest.approx(10.0)


def test_settling_is_interpolated_between_the_last_two_samples():
    t = np.linspace(0, 1, 11)
    y = np.concatenate([[0.0], np.full(10, 0.6)])
    assert settling_time(t, y, 0.6).value == pytest.approx(0.1 * (0.6 - 0.012) / 0.6, rel=1e-9)


def test_response_never_outside_the_band_settles_at_the_start():
    t, y = first_order()
    st = settling_time(t, y, 0.6, band=1.0)  # |y - r| <= 0.6 from the first sample on
    assert st.value == 0.0 and st.reason == ""


def test_no_step_is_reported():
    t = np.linspace(0, 1, 11)
    y = np.full(11, 0.6)
    assert "no step" in rise_time(t, y, 0.6).reason


def test_a_settling_time_in_the_last_samples_says_the_output_does_not_track():
    # a link swinging through the reference: inside the 2 % band only at the last samples
    from bench.metrics import SETTLED_TAIL, output_metrics

    t = np.linspace(0.0, 10.0, 1001)
    swing = 0.6 + 0.5 * np.cos(2.0 * np.pi * 0.3 * t)
    swing[-3:] = 0.6  # passing through at the end
    z = np.zeros(len(t) - 1)
    m = output_metrics(t, np.r_[0.0, swing[1:]], 0.6, z, z, z, z)
    assert m["settling_time_s"] > 10.0 * (1 - SETTLED_TAIL)  # the time is kept
    assert any("not known to stay there" in r for r in m["reasons"])
    # a first-order response that settles at 3.9 s of 10 s is not flagged
    y = 0.6 * (1 - np.exp(-t))
    assert output_metrics(t, y, 0.6, z, z, z, z)["reasons"] == []
