"""The water-current estimate of the model-based controllers, its switch and the out-of-domain
fallback (control/estimation.py: CurrentEstimator, current_switch_rule, ControllerEstimation.prediction).

The estimate is replayed on the logs of the shipped PID flying the comparison's path (the PID
does not depend on it), so the test sees the estimator alone: the same measurements, fresh flags
and commands the controllers would feed it, with the shipped model as the water model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hnfn_auv.control.base import DATA_DIR, ControllerContext, Measurement, load_controller
from hnfn_auv.control.estimation import CurrentEstimator, CurrentSettings
from hnfn_auv.control.model_based import HNFNPredictor
from hnfn_auv.sim.comparison import ComparisonConfig, condition_scenario
from hnfn_auv.sim.runner import run_closed_loop
from hnfn_auv.vehicle import load_vehicle
from hnfn_auv.vehicle.sensors import MEAS_NAMES

MODEL = DATA_DIR / "hnfn-unsw-extended.json"
#: the comparison's strong current, held constant (its mean; the condition's is slowly varying)
CURRENT = (0.1, 0.28, 0.0)
DURATION = 150.0


def _fly(current):
    sc = condition_scenario("nominal", 0, ComparisonConfig(duration=DURATION))
    if current is not None:
        sc = sc.model_copy(update={"current": sc.current.model_copy(update={"kind": "constant", "velocity_ned": current})})
    veh = load_vehicle(sc.vehicle)
    ctx = ControllerContext.from_vehicle(veh, sc.control_period)
    res = run_closed_loop(sc, load_controller("pid-default", ctx), progress=False, vehicle=veh)
    assert not res.diverged, res.message
    return res


@pytest.fixture(scope="module")
def logs():
    return {"nominal": _fly(None), "current": _fly(CURRENT)}


def replay(res, settings: CurrentSettings | None = None):
    """The estimator fed a run's measurements and commands sample by sample; returns it and the
    estimate (n, 2) and the switch state (n,) after each sample."""
    pred = HNFNPredictor(str(MODEL), ("X", "M", "N"), adapt=False)
    lo, hi = pred.state_domain()
    est = CurrentEstimator(settings or CurrentSettings(), 0.1, lo, hi)
    est.bind(pred.template)
    est.reset()
    c = res.columns
    Y = np.column_stack([c[f"meas_{n}"] for n in MEAS_NAMES])
    F = np.column_stack([c[f"fresh_{n}"] for n in MEAS_NAMES]).astype(bool)
    U = np.column_stack([c[f"cmd_{n}"] for n in pred.online.input_names])
    C, on = [], []
    for k in range(len(c["t"])):
        est.update(Y[k], F[k], float(c["t"][k]), pred._i_aux)
        est.set_command(U[k])
        C.append(est.c.copy())
        on.append(est.active)
    return est, np.array(C), np.array(on)


def test_estimate_converges_on_a_constant_current(logs):
    """0.30 m/s, mostly across the first leg: the estimate is within 0.05 m/s (a sixth of the
    current) of the truth from 60 s on, and the switch is on from then on. Measured 2026-12-16 on
    this log: switched on at 1.5 s; largest error after 20 / 40 / 60 s 0.071 / 0.044 / 0.043 m/s
    (the along-track component converges only after the first turn)."""
    res = logs["current"]
    est, C, on = replay(res)
    t = res.columns["t"]
    err = np.hypot(C[:, 0] - CURRENT[0], C[:, 1] - CURRENT[1])
    late = t >= 60.0
    assert np.max(err[late]) < 0.05, float(np.max(err[late]))
    assert on[late].all() and est.switch_ons == 1
    # not a filter that starts at the answer: the error at the start is the whole current
    assert err[0] > 0.25


def test_switch_stays_off_in_a_nominal_run(logs):
    """Still water, the same path: never switched on (measured 2026-12-16: largest |ĉ| 0.088 m/s
    at 72 s, in a turn, not significant; 0.005 m/s at the end)."""
    est, C, on = replay(logs["nominal"])
    assert est.switch_ons == 0 and not on.any()
    assert np.hypot(*C[-1]) < 0.4 * est.threshold
    # the threshold is the model's own: half its trained sway range (about 0.05 m/s)
    assert 0.02 < est.threshold < 0.1


def test_fallback_plans_with_the_measured_velocities_outside_the_model_domain():
    """A sway of 0.3 m/s (6x the trained range) puts the 2-DOF on the fallback: the velocities it
    plans with are the measured ones held; inside the domain, the model's own rollout."""
    from hnfn_auv.control.model_based import build_hnfn_2dof

    veh = load_vehicle("unsw-canberra")
    ctx = ControllerContext.from_vehicle(veh, 0.1)
    ctl = build_hnfn_2dof(str(MODEL), ctx, {"current": {"enabled": False}})
    y = np.zeros(12)
    y[MEAS_NAMES.index("u")] = 0.8
    fresh = np.ones(12, dtype=bool)
    est = ctl.estimation
    nu_model = np.tile(np.array([0.81, 0.01, 0.0, 0.0, 0.0, 0.001]), (5, 1))
    m_in = Measurement(0.0, y, fresh)
    assert est.water_relative(m_in, ctl.predictor) is m_in and not est.outside
    np.testing.assert_array_equal(est.prediction(nu_model, m_in), nu_model)
    y2 = y.copy()
    y2[MEAS_NAMES.index("v")] = 0.3
    m_out = Measurement(0.1, y2, fresh)
    est.water_relative(m_out, ctl.predictor)
    assert est.outside
    held = est.prediction(nu_model, m_out)
    np.testing.assert_array_equal(held, np.tile(y2[6:12], (5, 1)))
    assert ctl.stats()["fallback_samples"] == 1


def test_the_compiled_step_rotates_the_current_into_body_axes():
    """The kernel's body-frame current R(Θ)ᵀ c (what the model's velocities are corrected by)
    equals the rotation written out with numpy, at a pitched, rolled, turned attitude, and a
    sample without a fresh DVL reading leaves the estimate unchanged."""
    from hnfn_auv.control.estimation import _I_ANG, _I_NU6, _I_UVW, body_from_ned, current_filter_step

    y = np.zeros(12)
    ang = (0.2, -0.3, 2.5)
    for n, a in zip(("phi", "theta", "psi"), ang):
        y[MEAS_NAMES.index(n)] = a
    fresh = np.zeros(12, dtype=bool)
    c = np.array([0.12, -0.27])
    P = np.eye(2) * 0.01
    o_k, nu_w = np.zeros(3), np.zeros(6)
    up = current_filter_step(y, fresh, 1.0, np.zeros(6), True, _I_ANG, _I_UVW, _I_NU6, np.array([1]), c, P, np.zeros(1),
                             np.zeros(3), 1e-5, 30.0, 0.1, np.full(3, 1e-4), o_k, nu_w)
    assert up == 0
    np.testing.assert_allclose(c, [0.12, -0.27])
    expected = body_from_ned(*ang)[:, :2] @ c
    np.testing.assert_allclose(o_k, expected, rtol=0, atol=1e-15)
    # and R(Θ)ᵀ is the inverse of the body-to-NED rotation: a body vector goes back to (N, E)
    R = body_from_ned(*ang).T
    np.testing.assert_allclose(R @ body_from_ned(*ang), np.eye(3), atol=1e-12)
