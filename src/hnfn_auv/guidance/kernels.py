"""Compiled guidance kernels: the LOS law, the reference filter and the braking speed profile.

One implementation each: :class:`~hnfn_auv.guidance.los.LOSGuidance`,
:class:`~hnfn_auv.guidance.los.ReferenceFilter` and :func:`~hnfn_auv.guidance.reference.speed_profile`
call these kernels from Python, and the compiled closed loop (``hnfn_auv.sim.closed_loop``) calls
them from its own kernel. The flat layouts are named here and stay behind those classes:

- a leg table ``geo`` (``n_legs + 1`` rows; the last row holds the final waypoint only), columns
  ``GEO_*``: waypoint x, y, z, 3-D length, horizontal length, cos / sin of the azimuth, azimuth,
  slope, cos of the slope, path length before the leg;
- the LOS parameters ``par`` (``LP_*``) and its state ``st`` (``LS_*``);
- a reference filter's parameters ``[omega, zeta, max_rate]`` (``FP_*``; max_rate inf = none) and
  state ``[x, v, initialised]`` (``FS_*``);
- the corners of a braking profile ``(m, 2)``: path length of each interior waypoint and the
  weight of its dip (``min(1, |turn| / 90 deg)``);
- the output row ``out`` (``GO_*``), the runner's guidance log row.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .angles import wrap_pi

__all__ = ["GEO_COLUMNS", "limited_track", "los_update", "ref_filter_update", "speed_at", "tracking_errors"]

# leg table columns
GEO_X, GEO_Y, GEO_Z, GEO_LEN, GEO_LH, GEO_CA, GEO_SA, GEO_AZ, GEO_GAMMA, GEO_CG, GEO_S0 = range(11)
GEO_COLUMNS = 11
# LOS parameters
(LP_SPEED, LP_LOOKAHEAD, LP_LOOKAHEAD_DEPTH, LP_SWITCH, LP_MAX_PITCH, LP_SIGMA, LP_START, LP_BLEND, LP_TURN_SPEED,
 LP_BRAKE, LP_TOTAL, LP_HAS_HF, LP_HAS_PF, LP_HAS_TURN) = range(14)
LP_SIZE = 14
# LOS state
LS_LEG, LS_E_INT, LS_OFFSET, LS_S_SWITCH, LS_S_REF, LS_T_LAST, LS_HAS_T_LAST = range(7)
LS_SIZE = 7
# reference filter parameters and state
FP_OMEGA, FP_ZETA, FP_MAX_RATE = range(3)
FS_X, FS_V, FS_INIT = range(3)
# output row (the runner's guidance log): the first 13 in this order, then `finished`
(GO_PSI_D, GO_THETA_D, GO_R_D, GO_Q_D, GO_SPEED_D, GO_S_REF, GO_DIST, GO_ALONG, GO_CROSS, GO_DEPTH, GO_LEG, GO_PSI_REF,
 GO_THETA_REF, GO_FINISHED) = range(14)
GO_SIZE = 14


@njit(cache=True)
def ref_filter_update(p, s, r, dt):
    """One step of the second-order reference filter towards the angle ``r``: ``(wrapped angle, rate)``.

    ``x'' = w^2 (r - x) - 2 zeta w x'`` by semi-implicit Euler, the input unwrapped against the
    state, the rate clipped to +-max_rate; the first call starts the filter at ``r`` at rest."""
    if s[FS_INIT] == 0.0:
        s[FS_X] = r
        s[FS_V] = 0.0
        s[FS_INIT] = 1.0
        return wrap_pi(r), 0.0
    x = s[FS_X]
    target = x + wrap_pi(r - x)
    w = p[FP_OMEGA]
    acc = w * w * (target - x) - 2.0 * p[FP_ZETA] * w * s[FS_V]
    v = s[FS_V] + dt * acc
    mr = p[FP_MAX_RATE]
    v = min(max(v, -mr), mr)
    s[FS_V] = v
    s[FS_X] = x + dt * v
    return wrap_pi(s[FS_X]), v


@njit(cache=True)
def limited_track(x, v, target_err, rate, accel, dt):
    """One step of a rate- and acceleration-limited tracker of an angle.

    ``target_err`` is the (wrapped) distance to the target. The acceleration is the discrete
    time-optimal one of Han's tracking differentiator (``fhan``; J. Han, "From PID to active
    disturbance rejection control", IEEE Trans. Ind. Electron. 56(3), 2009, eq. 24): bang-bang on the
    braking curve of the sampled double integrator, linear within one sample of it, so the tracker
    lands on a constant target in finite time and stays there. Then ``v <- clip(v + dt a, ±rate)``,
    ``x <- x + dt v`` (the old rate, the integrator fhan is derived for), |a| <= accel.
    [measured, docs/control.md: the continuous braking curve ``sqrt(2 accel |e|)`` with the
    sample's acceleration limit limit-cycled about every constant target at 2.5 Hz, ±0.12 deg of
    pitch at the comparison's limits (0.5 rad/s²), the whole of the compared controllers' nominal
    pitch error floor]
    Returns the new (angle, rate).
    """
    h = dt
    d = accel * h
    d0 = h * d
    y = -target_err + h * v
    if abs(y) > d0:
        a0 = math.sqrt(d * d + 8.0 * accel * abs(y))
        g = v + 0.5 * (a0 - d) * math.copysign(1.0, y)
    else:
        g = v + y / h
    u = -accel * math.copysign(1.0, g) if abs(g) > d else -accel * g / d
    v_new = min(max(v + h * u, -rate), rate)
    return x + h * v, v_new


@njit(cache=True)
def tracking_errors(command, dt, rate, accel, wrap):
    """The errors ``command[k] - x[k]`` of the :func:`limited_track` tracker following ``command``
    from its first value at rest (wrapped angles when ``wrap``)."""
    x = command[0]
    v = 0.0
    err = np.empty(command.shape[0])
    for k in range(command.shape[0]):
        e = wrap_pi(command[k] - x) if wrap else command[k] - x
        err[k] = e
        x, v = limited_track(x, v, e, rate, accel, dt)
    return err


@njit(cache=True)
def speed_at(s, speed, turn_speed, brake_distance, corners):
    """The target speed at path length ``s``: ``speed`` minus a triangular dip towards ``turn_speed``
    within ``brake_distance`` of each corner (``corners[j] = (path length, weight)``)."""
    dip = 0.0
    for j in range(corners.shape[0]):
        dip = max(dip, corners[j, 1] * max(0.0, 1.0 - abs(s - corners[j, 0]) / brake_distance))
    return speed - (speed - turn_speed) * dip


@njit(cache=True)
def _frame(geo, k, north, east, down):
    dx = north - geo[k, GEO_X]
    dy = east - geo[k, GEO_Y]
    s_h = dx * geo[k, GEO_CA] + dy * geo[k, GEO_SA]
    e = -dx * geo[k, GEO_SA] + dy * geo[k, GEO_CA]
    lh = geo[k, GEO_LH]
    z0 = geo[k, GEO_Z]
    ez = down - (z0 + (geo[k + 1, GEO_Z] - z0) * s_h / lh)
    return s_h * geo[k, GEO_LEN] / lh, e, ez


@njit(cache=True)
def _blend(st, blend_distance, s):
    if st[LS_OFFSET] == 0.0:
        return 0.0
    f = 1.0 - (s - st[LS_S_SWITCH]) / blend_distance
    return st[LS_OFFSET] * min(max(f, 0.0), 1.0)


@njit(cache=True)
def los_update(geo, par, st, hf_p, hf_s, pf_p, pf_s, corners, t, north, east, down, dt, out):
    """Lookahead LOS guidance at time ``t`` for a vehicle at (north, east, down); writes ``out``.

    The law of :class:`~hnfn_auv.guidance.los.LOSGuidance` (see its module docstring): leg switch
    at the switching plane with a continuous along-track position, integral LOS on the
    cross-track error, pitch from the depth error, optional reference filters, and the
    along-track target moving at the guidance speed (or the braking profile)."""
    n_legs = geo.shape[0] - 1
    last = n_legs - 1
    k = int(st[LS_LEG])
    s, e, ez = _frame(geo, k, north, east, down)
    sw = par[LP_SWITCH]
    if k < last and s >= geo[k, GEO_LEN] - sw:
        before = geo[k, GEO_S0] + s + _blend(st, par[LP_BLEND], s)
        while k < last and s >= geo[k, GEO_LEN] - sw:
            k += 1
            s, e, ez = _frame(geo, k, north, east, down)
        st[LS_OFFSET] = before - (geo[k, GEO_S0] + s)
        st[LS_S_SWITCH] = s
    st[LS_LEG] = k
    delta = par[LP_LOOKAHEAD]
    sigma = par[LP_SIGMA]
    if sigma > 0.0:
        ee = e + sigma * st[LS_E_INT]
        st[LS_E_INT] += dt * delta * e / (delta * delta + ee * ee)
    psi_d = wrap_pi(geo[k, GEO_AZ] - math.atan((e + sigma * st[LS_E_INT]) / delta))
    theta_d = -geo[k, GEO_GAMMA] + math.atan(ez * geo[k, GEO_CG] / par[LP_LOOKAHEAD_DEPTH])
    mp = par[LP_MAX_PITCH]
    theta_d = min(max(theta_d, -mp), mp)
    r_d = 0.0
    q_d = 0.0
    if par[LP_HAS_HF] != 0.0:
        psi_d, r_d = ref_filter_update(hf_p, hf_s, psi_d, dt)
    if par[LP_HAS_PF] != 0.0:
        theta_d, q_d = ref_filter_update(pf_p, pf_s, theta_d, dt)
    tau = t - par[LP_START]
    total = par[LP_TOTAL]
    if par[LP_HAS_TURN] == 0.0:
        s_ref = min(max(tau, 0.0) * par[LP_SPEED], total)
        speed_d = par[LP_SPEED] if 0.0 <= tau and s_ref < total else 0.0
    else:
        if 0.0 <= tau and st[LS_S_REF] < total:
            speed_d = speed_at(st[LS_S_REF], par[LP_SPEED], par[LP_TURN_SPEED], par[LP_BRAKE], corners)
        else:
            speed_d = 0.0
        if st[LS_HAS_T_LAST] != 0.0 and tau > 0.0:
            st[LS_S_REF] = min(st[LS_S_REF] + speed_d * (t - st[LS_T_LAST]), total)
        s_ref = st[LS_S_REF]
    st[LS_T_LAST] = t
    st[LS_HAS_T_LAST] = 1.0
    dist = geo[k, GEO_S0] + s + _blend(st, par[LP_BLEND], s)
    out[GO_PSI_D] = psi_d
    out[GO_THETA_D] = theta_d
    out[GO_R_D] = r_d
    out[GO_Q_D] = q_d
    out[GO_SPEED_D] = speed_d
    out[GO_S_REF] = s_ref
    out[GO_DIST] = dist
    out[GO_ALONG] = s_ref - dist
    out[GO_CROSS] = e
    out[GO_DEPTH] = ez
    out[GO_LEG] = k
    out[GO_PSI_REF] = psi_d
    out[GO_THETA_REF] = theta_d
    out[GO_FINISHED] = 1.0 if (k == last and s >= geo[k, GEO_LEN]) else 0.0


def leg_table(path) -> np.ndarray:
    """The ``geo`` table of a :class:`~hnfn_auv.guidance.paths.WaypointPath`."""
    n = path.n_legs
    geo = np.zeros((n + 1, GEO_COLUMNS))
    geo[:, GEO_X:GEO_Z + 1] = path.waypoints
    geo[:n, GEO_LEN] = path.length
    geo[:n, GEO_LH] = path.horizontal_length
    geo[:n, GEO_CA] = [math.cos(a) for a in path.azimuth]
    geo[:n, GEO_SA] = [math.sin(a) for a in path.azimuth]
    geo[:n, GEO_AZ] = path.azimuth
    geo[:n, GEO_GAMMA] = path.slope
    geo[:n, GEO_CG] = [math.cos(g) for g in path.slope]
    geo[:n, GEO_S0] = path.start_distance
    return geo
