"""Sensor noise and speed of the model-based controllers (docs/control.md, "Off-nominal robustness").

- the estimator's switch rule (``enabled = "auto"``): raw measurements at navigation-grade noise,
  the estimate at 5 % noise, with hysteresis;
- the compiled kernels that replaced Python code, against the Python they replaced (1e-12): the
  reference over the horizon (``control.kernels.preview_horizon``) and a sub-model's regressors
  (``ident.kernels.sub_regressors``);
- the adaptive HNFN of the comparison under 5 % noise (pitch 10.7 deg on main before the fix).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hnfn_auv.control.estimation import ControllerEstimation, EstimatorSettings, switch_rule

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "hnfn_auv" / "control" / "data" / "hnfn-unsw-extended.json"


# ----------------------------------------------------------------------------- switch rule


def test_switch_rule_threshold_and_hysteresis():
    sd = np.zeros(9)
    thr = 0.25
    sd[7] = math.radians(0.1)
    assert not switch_rule(sd, False, thr)
    sd[7] = math.radians(0.3)
    assert switch_rule(sd, False, thr)
    sd[7] = math.radians(0.22)  # between 0.8 thr and thr: keeps its state
    assert switch_rule(sd, True, thr) and not switch_rule(sd, False, thr)
    sd[7] = math.radians(0.19)
    assert not switch_rule(sd, True, thr)
    sd[7], sd[6] = 0.0, math.radians(0.5)  # roll decides as well
    assert switch_rule(sd, False, thr)
    sd[:] = 0.0
    sd[8] = math.radians(5.0)  # the heading's (turn-inflated) estimate does not
    assert not switch_rule(sd, False, thr)


class _Pred:
    """The predictor surface ControllerEstimation reads (no model: the filter's prior is its last estimate)."""

    adapt = False

    class online:  # noqa: N801 - mimics the attribute
        _has_prev = False


def _fly(noise_deg: float, n: int = 600):
    from hnfn_auv.control.base import Measurement
    from hnfn_auv.vehicle.sensors import MEAS_INDEX

    est = ControllerEstimation(EstimatorSettings(), 0.1, np.array([10.0, 10.0, 10.0]))
    est.reset(_Pred)
    rng = np.random.default_rng(3)
    used = []
    for k in range(n):
        t = 0.1 * k
        y = np.zeros(12)
        y[MEAS_INDEX["theta"]] = math.radians(5.0 * math.sin(0.05 * t)) + math.radians(noise_deg) * rng.standard_normal()
        y[MEAS_INDEX["phi"]] = math.radians(noise_deg) * rng.standard_normal()
        y[MEAS_INDEX["u"]] = 0.8
        m = Measurement(t, y, np.ones(12, dtype=bool))
        out = est.measurement(m, _Pred)
        used.append(out is not m)
    return est, np.array(used)


def test_auto_estimator_uses_the_estimate_only_under_noise():
    assert EstimatorSettings().enabled == "auto"
    est, used = _fly(0.1)  # the comparison's navigation-grade attitude noise
    assert not used.any() and est.stats()["estimate_used_samples"] == 0
    est, used = _fly(0.5)  # its 5 % noise condition
    assert used[50:].all() and est.stats()["estimate_used_samples"] >= 590
    assert math.degrees(est.estimator.noise_std[7]) == pytest.approx(0.5, rel=0.25)


# ----------------------------------------------------------------------------- kernels


def _horizon_numpy(theta_now, psi_now, speed_now, pv_dt, pv_theta, pv_psi, pv_speed, H, dt):
    """The Python implementation that ``preview_horizon`` replaced (model_based.reference_horizon)."""
    from hnfn_auv.guidance.angles import wrap_angle

    zr = np.zeros((H, 3))
    wr = np.zeros((H, 3))
    n = len(pv_theta)
    t_all = pv_dt * np.arange(n + 1)
    tq = dt * np.arange(1, H + 1)
    dth = np.diff(pv_theta)
    dps = wrap_angle(np.diff(pv_psi))
    d0 = (dth[0], dps[0]) if n >= 2 else (0.0, 0.0)
    th = theta_now + np.concatenate(([0.0], np.cumsum(np.concatenate(([d0[0]], dth)))))
    ps = psi_now + np.concatenate(([0.0], np.cumsum(np.concatenate(([d0[1]], dps)))))
    zr[:, 1] = np.interp(tq, t_all, th)
    zr[:, 2] = np.interp(tq, t_all, ps)
    if pv_speed is None:
        wr[:, 0] = speed_now
    else:
        wr[:, 0] = np.interp(tq, t_all, np.concatenate(([speed_now], pv_speed)))
    wr[:, 1] = np.diff(np.concatenate(([theta_now], zr[:, 1]))) / dt
    wr[:, 2] = np.diff(np.concatenate(([psi_now], zr[:, 2]))) / dt
    return zr, wr


@pytest.mark.parametrize("n,pv_dt,H,with_speed", [(40, 0.1, 20, True), (40, 0.1, 8, False), (7, 0.25, 20, True),
                                                  (1, 0.1, 5, True), (12, 0.05, 30, False)])
def test_preview_horizon_matches_the_python_it_replaced(n, pv_dt, H, with_speed):
    from hnfn_auv.control.kernels import preview_horizon

    rng = np.random.default_rng(n + H)
    pv_theta = np.cumsum(rng.normal(0, 0.01, n))
    pv_psi = (np.cumsum(rng.normal(0.3, 0.2, n)) + math.pi) % (2 * math.pi) - math.pi  # crosses ±180°
    pv_speed = 0.8 + rng.normal(0, 0.02, n) if with_speed else None
    zr, wr = np.empty((H, 3)), np.empty((H, 3))
    preview_horizon(0.05, 3.0, 0.79, pv_dt, pv_theta, pv_psi, pv_speed if with_speed else pv_theta, with_speed, 0.1,
                    zr, wr)
    z0, w0 = _horizon_numpy(0.05, 3.0, 0.79, pv_dt, pv_theta, pv_psi, pv_speed, H, 0.1)
    np.testing.assert_allclose(zr, z0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(wr, w0, rtol=0, atol=1e-10)  # differences over dt: 1e-12 / 0.1


def test_sub_regressors_match_a_python_reference():
    from hnfn_auv.ident import kernels as K
    from hnfn_auv.ident.identifier import CoupledIdentifier

    m = CoupledIdentifier.load(SHIPPED)
    rng = np.random.default_rng(0)
    L = m.max_lag + 1
    hy = rng.normal(0, 0.3, (L, m.n_outputs))
    hu = rng.normal(0, 3.0, (L, m.n_inputs))
    aux = rng.normal(0, 0.1, m.n_aux)
    for j in range(m._SI.shape[0]):
        n_all, ro = int(m._SI[j, 1]), int(m._SI[j, 4])
        x, inside, raw = np.empty(n_all), np.empty(n_all), np.empty(n_all)
        lin, N = K.sub_regressors(m._SI, m._SF, m._RI, m._RF, j, hy, hu, aux, x, inside, raw)
        lim = float(m._SF[j, 7])
        ref_raw, ref_lin = [], float(m._SF[j, 8])
        for q in range(n_all):
            kind, idx, lag = (int(v) for v in m._RI[ro + q])
            ny = m.n_outputs
            aux_fn = {1: lambda: math.sin(aux[idx]), 2: lambda: math.cos(aux[idx])}
            v = {0: lambda: hu[lag, idx], 1: lambda: hy[lag, idx], 2: lambda: aux[idx], 3: lambda: hy[0, idx] * hy[0, lag],
                 4: lambda: abs(hy[0, idx]) * hy[0, lag], 5: lambda: hu[0, idx] * hu[0, lag],
                 6: lambda: abs(hu[0, idx]) * hu[0, lag], 7: lambda: hy[0, idx] * hu[0, lag],
                 8: lambda: hy[0, idx] * hy[0, lag // ny] * hy[0, lag % ny],  # the degree-3 products
                 # the restoring terms: sin a, cos a, sin a cos b (16 + b), cos a cos b (32 + b)
                 9: lambda: aux_fn[lag]() if lag in aux_fn else
                 (math.cos(aux[idx]) * math.cos(aux[lag - 32]) if lag >= 32 else math.sin(aux[idx]) * math.cos(aux[lag - 16]))
                 }[kind]()
            off, sc, co = m._RF[ro + q]
            if lim > 0 and kind >= 3 and kind != 8:  # the products and restoring terms clipped, the triples not
                v = min(max(v, off - lim * sc), off + lim * sc)
            ref_raw.append(v)
            ref_lin += co * v
        ref_raw = np.array(ref_raw)
        xr = (ref_raw[:N] - m._RF[ro:ro + N, 0]) / m._RF[ro:ro + N, 1]
        np.testing.assert_allclose(raw, ref_raw, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x[:N], np.clip(xr, -lim, lim), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(inside[:N], (np.abs(xr) <= lim).astype(float))
        assert lin == pytest.approx(ref_lin, abs=1e-12)


# ----------------------------------------------------------------------------- adaptive HNFN


def test_comparison_adaptive_hnfn_stays_bounded_under_noise():
    """Seed 8 of the comparison's 5 % noise condition: with the identifier's on-line step at the
    paper's bound (1: the whole one-step error) the backbone model's sensitivity wandered and the
    paper's law drove pitch to 40 deg within 100 s (10.7 deg mean over the 10 seeds of the full
    comparison); the comparison bounds it as for the model-based controllers (0.02)."""
    from hnfn_auv.control.model_based import MODEL_STEP_LIMIT
    from hnfn_auv.sim import comparison as C
    from hnfn_auv.sim.runner import run_closed_loop

    loops = json.loads((Path(__file__).parent / "data" / "comparison_hnfn_loops.json").read_text())["loops"]
    spec = {"identifier": str(SHIPPED), "hnfn": {"loops": loops}}
    cfg = C.ComparisonConfig(duration=100.0)
    sc = C.condition_scenario("noise_5pct", 8, cfg)
    ctrl = C.build_compared("hnfn_adaptive", spec, sc)
    assert ctrl.identifier.step_limit == pytest.approx(MODEL_STEP_LIMIT)
    res = run_closed_loop(sc, ctrl, progress=False)
    assert not res.diverged
    assert res.metrics["pitch_rmse_deg"] < 1.0


# ----------------------------------------------------------------------------- guidance


def _corrections(filter_s: float, noise: float, offset: float, n: int = 600):
    from hnfn_auv.guidance.angles import wrap_angle
    from hnfn_auv.sim.scenario import build_guidance, load_scenario

    sc = load_scenario("compare-zigzag")
    sc = sc.model_copy(update={"guidance": sc.guidance.model_copy(update={"error_filter_s": filter_s})})
    g = build_guidance(sc)
    g.reset()
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        t = 0.1 * k
        i = g.index(t)
        x, y, z = g.plan.position[i]
        psi = g.plan.psi[i]
        # from 10 s on a point `offset` m to the right of the planned point; plus white noise
        d = offset if k >= 100 else 0.0
        x, y = x - d * math.sin(psi), y + d * math.cos(psi)
        o = g.update(t, x + noise * rng.standard_normal(), y + noise * rng.standard_normal(), z, 0.1)
        out.append(float(wrap_angle(o.psi_d - o.psi_ref)))
    return np.array(out)


def test_guidance_error_filter_removes_position_noise_not_offsets():
    raw = _corrections(0.0, 0.5, 0.0)
    filt = _corrections(2.5, 0.5, 0.0)
    assert np.std(filt[100:]) < 0.3 * np.std(raw[100:])  # white noise through a 2.5 s filter at 10 Hz: ~0.14x
    steady = _corrections(2.5, 0.0, 1.0)
    assert steady[-1] == pytest.approx(-math.atan(1.0 / 8.0), abs=1e-6)  # unit gain on a steady offset
    assert abs(steady[99]) < 1e-12 and 0.0 < abs(steady[105]) < 0.3 * abs(steady[-1])  # ... reached through the lag
