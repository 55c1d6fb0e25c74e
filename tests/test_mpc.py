"""hnfn_mpc: the QP against scipy, the restart from the measurement, the preview, REMUS actuators."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from hnfn_auv.control.base import ControllerContext, Measurement, Reference, ReferencePreview
from hnfn_auv.control.model_based import build_hnfn_2dof, reference_horizon
from hnfn_auv.control.mpc import MPC_BOUNDS, build_hnfn_mpc
from mbc_models import Hold, fly_recording, remus_model, step_scenario, unsw_model

CTX = ControllerContext(("X", "M", "N"), (-10.0, -5.0, -5.0), (10.0, 5.0, 5.0), 0.1)


def _meas(theta=0.0, psi=0.0, u=0.8, q=0.0, r=0.0, fresh=True):
    y = np.zeros(12)
    y[[4, 5, 6, 10, 11]] = [theta, psi, u, q, r]
    return Measurement(0.0, y, np.full(12, fresh))


def test_qp_solution_respects_the_limits_and_matches_scipy_on_a_small_case():
    ctl = build_hnfn_mpc(unsw_model(), CTX, {"horizon": 5, "blocks": (1, 1, 3), "eps": 1e-7, "max_iter": 20000})
    m = _meas(theta=0.0, psi=0.0)
    ref = Reference(0.0, math.radians(60.0), math.radians(20.0), 3.0, 0.8)  # far: the limits are active
    ctl.predictor.observe(m)
    lin = ctl.linearise(m, ref)
    P, q = ctl.qp(lin)
    assert P.shape == (9, 9)  # 3 inputs x 3 blocks
    x = ctl.solve_qp(P, q, lin["tau_bar"].T.ravel()[ctl._first])
    assert x is not None and ctl.last["status"] == "solved"
    lo, hi = ctl._lo, ctl._hi
    assert np.all(x >= lo - 1e-6 * (hi - lo)) and np.all(x <= hi + 1e-6 * (hi - lo))
    assert np.any(np.isclose(x, hi, atol=1e-4)) or np.any(np.isclose(x, lo, atol=1e-4))  # a bound is active

    f = lambda v: 0.5 * v @ P @ v + q @ v  # noqa: E731
    ref_sol = minimize(f, np.clip(np.zeros_like(x), lo, hi), jac=lambda v: P @ v + q, bounds=list(zip(lo, hi)),
                       method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})
    assert ref_sol.success
    np.testing.assert_allclose((x - ref_sol.x) / np.repeat(ctl.urange, 3), 0.0, atol=1e-4)  # of each input's range
    assert f(x) <= ref_sol.fun + 1e-6 * abs(ref_sol.fun)


def test_restart_from_the_latest_measurement():
    # without the offset-free ramp on u (on by default; tests/test_backbone.py tests it), the first
    # predicted sample is exactly the identifier's own step from the measurement
    ctl = build_hnfn_mpc(unsw_model(), CTX, {"backbone": {"offset_outputs": []}})
    ref = Reference(0.0, 0.0, 0.0, 0.0, 0.8)
    for k in range(5):
        ctl.step(_meas(), ref, 0.1)
    # the vehicle was knocked: pitch rate and pitch jump in the measurement
    m = _meas(theta=0.1, q=0.05)
    twin = copy.deepcopy(ctl.predictor.online)  # the identifier in the same state; its own step below
    ctl.predictor.observe(m)
    lin = ctl.linearise(m, ref)
    nu_next = twin.step(lin["tau_bar"][0], m.y[6:12], a_meas=m.y[[3, 4]], adapt=False)
    np.testing.assert_allclose(lin["nu_bar"][0], nu_next, rtol=1e-12, atol=1e-12)
    assert lin["nu_bar"][0, 4] > 0.03  # starts from the measured q, not from the old prediction (0)
    # loop outputs start at the measured pitch (trapezoid from θ(k) = 0.1)
    assert lin["z_bar"][0, 1] == pytest.approx(0.1 + 0.05 * (0.05 + lin["nu_bar"][0, 4]), abs=1e-12)


def test_reference_preview_and_the_fallback():
    ref = Reference(0.0, math.radians(179.0), 0.0, 0.0, 0.8, r_d=0.0, q_d=0.01)
    zr, wr = reference_horizon(ref, math.radians(-179.0), 5, 0.1)
    np.testing.assert_allclose(zr[:, 2], math.radians(-181.0))  # unwrapped next to ψ = -179°
    np.testing.assert_allclose(zr[:, 1], 0.01 * 0.1 * np.arange(1, 6))  # extrapolated at q_d
    np.testing.assert_allclose(wr[:, 1], 0.01)
    # a preview crossing ±180°, sampled at 0.2 s, resampled at 0.1 s and held after its end; its
    # increments are added to the reference now (a guidance correction of +0.5° now persists)
    pv = ReferencePreview(0.2, np.array([0.0, 0.02, 0.03]), np.radians([179.5, -179.5, -179.0]), np.array([0.8, 1.0, 1.0]))
    ref = Reference(0.0, math.radians(180.0), 0.01, 0.0, 0.8, preview=pv)
    zr, wr = reference_horizon(ref, math.radians(179.0), 8, 0.1)
    np.testing.assert_allclose(np.degrees(zr[:, 2]), [180.5, 181.0, 181.5, 182.0, 182.25, 182.5, 182.5, 182.5], atol=1e-9)
    np.testing.assert_allclose(zr[:, 1], [0.02, 0.03, 0.04, 0.05, 0.055, 0.06, 0.06, 0.06], atol=1e-12)
    np.testing.assert_allclose(wr[:, 0], [0.8, 0.8, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(wr[:4, 2], np.radians([5.0, 5.0, 5.0, 5.0]), atol=1e-9)
    with pytest.raises(ValueError, match="ReferencePreview"):
        ReferencePreview(0.1, np.zeros(3), np.zeros(2))


def test_tunable_vectors_round_trip():
    ctl = build_hnfn_mpc(unsw_model(), CTX)
    v = ctl.tunable_parameters()
    assert v.shape == (9,) and MPC_BOUNDS.shape == (9, 2) and np.all((MPC_BOUNDS[:, 0] <= v) & (v <= MPC_BOUNDS[:, 1]))
    step = np.r_[np.full(8, 0.5), -0.5]  # restart_gain is at most 1
    other = ctl.with_parameters(v + step)
    np.testing.assert_allclose(other.tunable_parameters(), v + step)
    assert other.settings.q[1] == pytest.approx(ctl.settings.q[1] * 10**0.5)
    assert ctl.with_parameters(MPC_BOUNDS[:, 0]).settings.q_cross == 0.0  # the box's lower end: the cross-track term off
    two = build_hnfn_2dof(unsw_model(), CTX)
    from hnfn_auv.control.model_based import TWO_DOF_BOUNDS

    w = two.tunable_parameters()
    assert w.shape == (9,) and TWO_DOF_BOUNDS.shape == (9, 2) and np.all((TWO_DOF_BOUNDS[:, 0] <= w) & (w <= TWO_DOF_BOUNDS[:, 1]))
    np.testing.assert_allclose(two.with_parameters(w - 1).settings.kp, np.array(two.settings.kp) / 10)


@pytest.mark.parametrize("kind", ["mpc", "2dof"])
def test_remus_with_propeller_stern_plane_and_rudder(kind):
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("remus100-pvs")
    ctx = ControllerContext.from_vehicle(veh, 0.1)
    assert ctx.output_names == ("delta_r", "delta_s", "n")
    ctl = (build_hnfn_mpc if kind == "mpc" else build_hnfn_2dof)(remus_model(), ctx)
    for heading, pitch in ((30.0, 5.0), (30.0, 0.0)):
        sc = step_scenario("remus100-pvs", speed=1.5, duration=40.0, heading=heading, pitch=pitch)
        res, U = fly_recording(sc, ctl)
        cruise, _ = fly_recording(sc, Hold(ctx.output_names, [0.0, 0.0, 1200.0]))
        assert np.all(U >= np.asarray(veh.input_min)) and np.all(U <= np.asarray(veh.input_max))
        for key in ("pitch_rmse_deg", "yaw_rmse_deg"):
            if cruise.metrics[key] > 1.0:
                assert res.metrics[key] < 0.25 * cruise.metrics[key], (key, res.metrics[key], cruise.metrics[key])
        assert res.metrics["along_track_rmse_m"] < 2.0
        assert np.all(U[:, 2] > 500.0)  # the speed through the propeller
    # a level turn goes through the rudder, not the stern plane
    turn = slice(50, 150)
    assert np.ptp(U[turn, 0]) > 2 * np.ptp(U[turn, 1])


@pytest.mark.parametrize("kind", ["mpc", "2dof"])
def test_reset_and_pickling_give_the_same_run(kind):
    """A run after reset() does not depend on the run before (model as loaded, fresh solver);
    an unpickled controller (e.g. sent to a worker process) is the controller after reset()."""
    import pickle

    ctl = (build_hnfn_mpc if kind == "mpc" else build_hnfn_2dof)(unsw_model(), CTX)
    ref = Reference(0.0, 0.3, 0.05, 0.5, 0.8)

    def run(c):
        return np.array([c.step(_meas(q=0.01 * k), ref, 0.1) for k in range(15)])

    first = run(ctl)
    clone = pickle.loads(pickle.dumps(ctl))
    ctl.reset()
    np.testing.assert_array_equal(run(ctl), first)
    np.testing.assert_array_equal(run(clone), first)


def test_restart_gain_below_one_blends_the_measurement_into_the_prediction():
    ctl = build_hnfn_mpc(unsw_model(), CTX, {"restart_gain": 0.25})
    ref = Reference(0.0, 0.0, 0.0, 0.0, 0.8)
    for _ in range(5):
        ctl.step(_meas(), ref, 0.1)
    pred = ctl.predictor.online.prediction
    m = _meas(theta=0.1, q=0.05)
    ctl.predictor.observe(m)
    np.testing.assert_allclose(ctl.predictor._y0, pred + 0.25 * (m.y[6:12] - pred))
    np.testing.assert_array_equal(ctl.predictor._ym, m.y[6:12])  # the identifier still learns from the measurement
    z0, w0, _ = ctl._loops_now(m, ref)
    assert 0.0 < z0[1] < 0.1 * 0.5  # pitch: a quarter of the 0.1 rad innovation (plus the predicted motion)


def test_domain_margin_widens_the_model_range_away_from_the_middle_only():
    """``domain_margin``: each end of the model's input range moves out by the margin × the actuator
    range only where it lies away from the actuator range's middle (larger commands), clipped to
    the limits; an end towards the middle (the thrust's low end, near zero) is kept."""
    narrow = build_hnfn_mpc(unsw_model(), CTX, {"domain_margin": 0.0})
    wide = build_hnfn_mpc(unsw_model(), CTX, {"domain_margin": 0.05})
    pad = 0.05 * wide.urange
    mid = 0.5 * (wide.umin + wide.umax)
    for i in range(3):
        lo, hi = narrow.cmin[i], narrow.cmax[i]
        exp_lo = max(wide.umin[i], lo - pad[i]) if lo < mid[i] else lo
        exp_hi = min(wide.umax[i], hi + pad[i]) if hi > mid[i] else hi
        assert wide.cmin[i] == pytest.approx(exp_lo) and wide.cmax[i] == pytest.approx(exp_hi)
    x = wide.predictor.online.input_names.index("X")
    assert narrow.cmin[x] > 0 and wide.cmin[x] == narrow.cmin[x]  # no reverse thrust
    assert wide.cmax[x] > narrow.cmax[x]


def _turn_reference(H, psi_now=0.1, cross=0.4):
    """In a right turn at 0.06 rad/s, 0.4 m right of the plan, the planned heading 0.1 rad now."""
    t = 0.1 * np.arange(1, H + 1)
    pv = ReferencePreview(0.1, np.zeros(H), psi_now + 0.06 * t, np.full(H, 0.8), 0.0, psi_now)
    return Reference(0.0, psi_now - math.atan(cross / 8.0), 0.0, 0.0, 0.8, 0.06, 0.0, cross, 0.0, pv)


def test_cross_track_prediction_and_its_sensitivity_match_the_rollout():
    """The lateral offset ȳ is the trapezoid of u sin Δ + v cos Δ along the model's rollout from the
    guidance's offset; its input sensitivity Gy matches a finite difference of that rollout (the
    first sample's impulse, where the responses are exact)."""
    from hnfn_auv.control.model_based import integrate_loops

    ctl = build_hnfn_mpc(unsw_model(), CTX, {"q_cross": 1.0})
    y = np.zeros(12)
    y[[5, 6, 7, 11]] = [0.12, 0.8, 0.03, 0.05]  # heading, surge, sway (the slip of a turn), yaw rate
    m = Measurement(0.0, y, np.ones(12, dtype=bool))
    ref = _turn_reference(ctl.H)
    ctl.predictor.observe(m)
    lin = ctl.linearise(m, ref)
    assert "Gy" in lin and lin["Gy"].shape == (ctl.H, 3 * ctl.H)
    np.testing.assert_allclose(lin["z_ref"][:, 2], ref.preview.psi_d)  # the planned heading, not the corrected one
    z0, w0, C = ctl._loops_now(m, ref)

    def offset(tau):
        nu, _ = ctl.predictor.rollout(tau)
        psi = integrate_loops(z0, w0, nu @ C.T, lin["w_ref"][:, 0], ctl.dt)[:, 2]
        d = psi - lin["z_ref"][:, 2]
        rate = nu[:, 0] * np.sin(d) + nu[:, 1] * np.cos(d)
        d0 = 0.12 - 0.1
        rate0 = 0.8 * math.sin(d0) + 0.03 * math.cos(d0)
        return 0.4 + np.cumsum(0.05 * (np.r_[rate0, rate[:-1]] + rate))

    tb = lin["tau_bar"]
    np.testing.assert_allclose(lin["y_bar"], offset(tb), rtol=1e-9, atol=1e-12)
    for i in range(3):
        h = 0.02 * ctl.urange[i]
        tp = tb.copy()
        tp[0, i] += h
        fd = (offset(tp) - lin["y_bar"]) / h
        np.testing.assert_allclose(lin["Gy"][:, i * ctl.H], fd, rtol=0.05, atol=0.02 * np.abs(fd).max() + 1e-12)
    assert np.abs(lin["Gy"][:, 2 * ctl.H]).max() > 0  # the yaw moment moves the offset
    # off without the plan's heading (a LOS reference) or with q_cross = 0
    assert "Gy" not in ctl.linearise(m, Reference(0.0, 0.1, 0.0, 0.0, 0.8))
    off = build_hnfn_mpc(unsw_model(), CTX, {"q_cross": 0.0})
    off.predictor.observe(m)
    assert "Gy" not in off.linearise(m, ref)


def test_cross_track_term_steers_back_to_the_plan():
    """0.4 m right of the plan on a straight leg (heading on the plan): the QP's first yaw move turns
    left (towards the plan) with the cross-track term, and not without it."""
    H = 20
    pv = ReferencePreview(0.1, np.zeros(H), np.zeros(H), np.full(H, 0.8), 0.0, 0.0)
    ref = Reference(0.0, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 0.4, 0.0, pv)  # psi_d without a correction
    y = np.zeros(12)
    y[6] = 0.8
    m = Measurement(0.0, y, np.ones(12, dtype=bool))
    n_yaw = []
    for qc in (0.0, 10.0):
        ctl = build_hnfn_mpc(unsw_model(), CTX, {"q_cross": qc})
        n_yaw.append(ctl.step(m, ref, 0.1)[2])
    assert n_yaw[1] < n_yaw[0] - 0.05
