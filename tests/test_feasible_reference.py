"""Guidance fixes: continuous along-track target, brake before turn, the planned feasible reference."""

import math

import numpy as np
import pytest

from hnfn_auv.guidance import (
    FeasibleGuidance,
    FeasibleLimits,
    LOSGuidance,
    WaypointPath,
    plan_reference,
    square_wave_path,
    time_optimal_floor,
    zigzag_path,
)
from hnfn_auv.guidance.reference import plan_errors

CORNER = WaypointPath(np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [50.0, 50.0, 0.0]]))
LIM = FeasibleLimits(math.radians(4.0), math.radians(2.0), math.radians(2.0), math.radians(1.0))


def _fly_polyline(g, path, speed=0.8, dt=0.1, n=1200):
    """A point that moves exactly along the polyline at ``speed``; returns the guidance outputs."""
    outs = []
    for k in range(n):
        p = path.point_at(speed * k * dt)
        outs.append(g.update(k * dt, p[0], p[1], p[2], dt))
    return outs


def test_along_track_error_is_continuous_over_a_leg_switch():
    g = LOSGuidance(CORNER, speed=0.8, lookahead=8.0, switch_distance=4.0)
    outs = _fly_polyline(g, CORNER)
    e = np.array([o.along_track_error for o in outs])
    assert any(o.leg == 1 for o in outs)
    # the old target (s0[k] + s on the new leg) stepped by the 4 m left of the old leg at the switch
    assert np.max(np.abs(np.diff(e))) < 0.1
    # and the carried-over offset is gone a blend distance later
    assert abs(e[-1]) < 0.05


def test_brake_before_turn_lowers_the_target_speed_at_the_corner():
    g = LOSGuidance(CORNER, speed=0.8, lookahead=8.0, turn_speed=0.4, brake_distance=10.0)
    outs = _fly_polyline(g, CORNER, n=1000)
    v = np.array([o.speed_d for o in outs])
    s = np.array([o.s_ref for o in outs])
    assert v[0] == pytest.approx(0.8)
    near = np.abs(s - 50.0) < 0.5
    assert np.all(v[near] < 0.45)
    far = np.abs(s - 50.0) > 10.5
    assert np.allclose(v[far & (s < 99)], 0.8)


def test_plan_respects_rate_and_acceleration_limits_and_reaches_the_end():
    path = zigzag_path(seed=4)
    dt = 0.1
    plan = plan_reference(path, speed=0.8, limits=LIM, dt=dt, n_steps=int(path.total_length / 0.8 / dt) + 400,
                          lookahead=8.0, lookahead_depth=20.0, switch_distance=4.0)
    assert np.max(np.abs(plan.r)) <= LIM.yaw_rate + 1e-12
    assert np.max(np.abs(np.diff(plan.r))) / dt <= LIM.yaw_accel + 1e-9
    assert np.max(np.abs(plan.q)) <= LIM.pitch_rate + 1e-12
    assert np.max(np.abs(np.diff(plan.q))) / dt <= LIM.pitch_accel + 1e-9
    assert plan.leg[-1] == path.n_legs - 1
    assert np.linalg.norm(plan.position[-1, :2] - path.waypoints[-1, :2]) < 0.8 * 400 * dt + 5.0
    # heading and position consistent: the planned point moves along the planned heading
    v = np.diff(plan.position[:, :2], axis=0) / dt
    hd = np.arctan2(v[:, 1], v[:, 0])
    assert np.max(np.abs(np.angle(np.exp(1j * (hd - 0.5 * (plan.psi[1:] + plan.psi[:-1])))))) < 0.01


def test_a_vehicle_on_the_plan_has_no_error_and_no_correction():
    path = square_wave_path(n_legs=2, leg_length=60.0, descent_length=120.0, final_depth=10.0, constant_slope=True)
    plan = plan_reference(path, speed=0.8, limits=LIM, dt=0.1, n_steps=1500, lookahead=8.0)
    g = FeasibleGuidance(plan, lookahead=8.0)
    for k in range(0, 1500, 37):
        x, y, z = plan.position[k]
        o = g.update(k * 0.1, x, y, z, 0.1)
        assert abs(o.along_track_error) < 1e-9 and abs(o.cross_track_error) < 1e-9 and abs(o.depth_error) < 1e-9
        assert o.psi_d == pytest.approx(o.psi_ref) and o.theta_d == pytest.approx(o.theta_ref)
    # 1 m right of the plan: steer left, by atan(1 / 8)
    x, y, z = plan.position[100]
    psi = plan.psi[100]
    o = g.update(10.0, x - math.sin(psi), y + math.cos(psi), z, 0.1)
    assert o.cross_track_error == pytest.approx(1.0)
    assert o.psi_d == pytest.approx(o.psi_ref - math.atan(1 / 8.0))
    e = plan_errors(plan, plan.position[:50] + np.array([0.0, 0.0, 0.5]))
    assert np.allclose(e["depth"], 0.5)


def test_constant_slope_square_path_has_one_slope():
    p = square_wave_path(constant_slope=True)
    sl = p.slope[p.waypoints[1:, 2] < 100.0 - 1e-9]
    assert np.ptp(sl) < 1e-9 and sl[0] > 0
    assert p.waypoints[-1, 2] == pytest.approx(100.0)


def test_zigzag_is_seeded():
    a, b, c = zigzag_path(seed=1), zigzag_path(seed=1), zigzag_path(seed=2)
    assert np.array_equal(a.waypoints, b.waypoints) and not np.array_equal(a.waypoints, c.waypoints)
    desc = a.slope[a.slope > 1e-9]
    assert np.allclose(desc, math.radians(5.0))


def test_time_optimal_floor_of_a_step_with_a_rate_limit():
    """Rate limit r, no acceleration limit to speak of: e(t) = A - r t, RMSE^2 = A^3 / (3 r T)."""
    A, r, T, dt = 1.0, 0.1, 100.0, 0.001
    cmd = np.full(int(T / dt), A)
    cmd[0] = 0.0
    f = time_optimal_floor(cmd, dt, r, 1e6)
    assert f == pytest.approx(math.sqrt(A**3 / (3 * r * T)), rel=0.01)
    assert time_optimal_floor(cmd, dt, 2 * r, 1e6) < f
    assert time_optimal_floor(cmd, dt, r, 0.05) > f  # an acceleration limit only makes it worse


@pytest.mark.parametrize("target_deg", [0.05, 3.0, 40.0])
def test_limited_track_lands_on_a_constant_target_without_limit_cycling(target_deg):
    """The comparison's limits (rate 0.08 rad/s, acceleration 0.5 rad/s^2, 0.1 s): the tracker reaches a
    constant target within two samples of the time-optimal rest-to-rest move and stays on it at rest
    (the continuous braking curve limit-cycled about it at 2.5 Hz, +-0.12 deg)."""
    from hnfn_auv.guidance import limited_track

    rate, accel, dt = 0.08, 0.5, 0.1
    D = math.radians(target_deg)
    t_opt = D / rate + rate / accel if D > rate**2 / accel else 2.0 * math.sqrt(D / accel)
    x = v = 0.0
    xs, vs = [], []
    for _ in range(int(t_opt / dt) + 200):
        x, v = limited_track(x, v, D - x, rate, accel, dt)
        xs.append(x)
        vs.append(v)
    xs, vs = np.array(xs), np.array(vs)
    assert np.max(np.abs(vs)) <= rate + 1e-12 and np.max(np.abs(np.diff(vs))) <= accel * dt + 1e-12
    settled = int(np.flatnonzero(np.abs(xs - D) > 1e-9 * max(D, 1e-3))[-1]) + 1
    assert settled * dt <= t_opt + 2 * dt + 1e-9
    assert np.max(np.abs(vs[settled + 1:])) < 1e-12  # at rest (round-off)
    assert np.max(xs) - D <= 0.2 * accel * dt**2  # overshoot below a fifth of one sample's acceleration step (rate clipping)


def test_planned_pitch_is_steady_on_a_straight_descent():
    """On a constant-slope leg far from the corners the planned pitch neither oscillates nor steps."""
    path = zigzag_path(seed=0)
    lim = FeasibleLimits(math.radians(4.6), 0.5, math.radians(2.5), 0.5)
    dt = 0.1
    plan = plan_reference(path, speed=0.8, limits=lim, dt=dt, n_steps=3000, lookahead=8.0, lookahead_depth=20.0,
                          switch_distance=4.0)
    d = np.abs(np.diff(plan.q))
    # sample-to-sample changes of the planned pitch rate: at most a few samples per turn, never a sustained toggle
    assert np.mean(d > 0.1 * lim.pitch_accel * dt) < 0.02
