"""State estimation and robust adaptation for the model-based controllers (``hnfn_2dof``, ``hnfn_mpc``).

**Estimator** (:class:`ModelStateEstimator`): a Kalman filter on the body velocities and the
attitude, s = (u, v, w, p, q, r, φ, θ, ψ), whose process model is the controller's own identified
HNFN model:

- *prior*: the velocities are the identifier's one-step prediction ν̂(k|k−1) (made last sample
  from the previous estimate and the applied command); the angles follow the kinematics,
  (φ, θ, ψ)⁻ = (φ, θ, ψ) + Δt T(φ, θ) (p, q, r) (Euler, from the previous estimate);
- *covariance*: P⁻ = F P Fᵀ + Q with F = [[I, 0], [Δt T′, I]] (the velocity block taken as the
  identity **[choice: the HNFN's state Jacobian is not available analytically; the identity is the
  conservative choice, it forgets the prior no slower than the true, damped dynamics would]**);
- *update*: sequential scalar updates with the channels that took a fresh sample (the velocities
  of a 2 Hz DVL are updated at 2 Hz, the attitude and rates at 10 Hz); the heading innovation is
  wrapped.

Noise levels are **estimated on line**, so one configuration serves every sensor:

- measurement noise R_i from the second differences of channel i's fresh samples,
  R̂_i = EWMA(Δ²y_i²) / 6 (for white noise Var(y_k − 2y_{k−1} + y_{k−2}) = 6σ², the smooth signal's
  own second difference is small at the sample rate) [von Neumann's difference estimator];
- process noise Q_i (the model's one-step error; for the angles the Euler step's) by covariance matching of the
  innovations, E[e_i²] = (F P Fᵀ)_ii + Q_i + R_i: Q̂_i = max(q_min, EWMA(max(e_i² − (F P Fᵀ)_ii, 0)) − R̂_i)
  (Mehra, 1972; the clipping at 0 over-estimates Q, i.e. errs towards the measurement, and
  keeps the start, when P still carries its prior, from driving Q̂ to its floor)
- EWMAs with time constant ``noise_time_s`` and bias correction (as if started from the data).

With noise-free sensors R̂ → 0, the gain → 1 and the estimate is the measurement (the controllers
behave as without the estimator); with noisy sensors the estimate leans on the model.

**Adaptation guard** (:class:`AdaptationGuard`), for the identifier the controller adapts on line:

- *dead zone*: the model adapts at a sample only if some fresh velocity channel's innovation
  exceeds ``dead_zone`` times the spread it would have with an exact model, √(R̂ + (F P Fᵀ)_ii)
  (Peterson & Narendra, 1982: adaptation stops where the prediction error can be explained by the
  noise bound);
- *σ-modification and projection*: after each adapting step every model parameter θ is pulled
  towards its identified value θ₀ by the leak Δt/``leak_time_s`` (Ioannou & Kokotović, 1983) and
  projected onto the box |θ − θ₀| ≤ ``bound`` · (|θ₀| + m_b), m_b the mean |θ₀| of its block
  (centres, widths, weights; the mean over all parameters for a block that is all zeros): noise
  cannot drive the model away from the identified one;
- *freeze on saturation*: no adaptation while a command is at its limit (measured: it keeps the
  MPC's model from adapting into a sign-reversed effectiveness in the strong current,
  docs/control.md).

**Water current** (:class:`CurrentEstimator`, ``[current]``): the DVL measures velocity over
ground, the model knows velocity through still water. A Kalman filter on the NED current reads
the over-ground sway against a free-running copy of the model; while the estimate is significant
(:func:`current_switch_rule`) the controller's model observes sway and heave through the water.
**Fallback** (:meth:`ControllerEstimation.prediction`): outside the velocities the model was
trained on, the controllers plan with the measured velocities held (docs/control.md, "Model-based
control in a strong current").
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from hnfn_auv.vehicle.sensors import MEAS_INDEX, NU_NAMES

__all__ = ["EstimatorSettings", "ModelStateEstimator", "AdaptationGuard", "ControllerEstimation", "STATE_NAMES", "kf_step",
           "parameter_blocks", "switch_rule", "CurrentSettings", "CurrentEstimator", "current_switch_rule", "body_from_ned"]

#: the estimated channels, in the estimator's state order
STATE_NAMES = NU_NAMES + ("phi", "theta", "psi")
_IDX = np.array([MEAS_INDEX[n] for n in STATE_NAMES], dtype=np.int64)
_N = 9
_I_PSI_S = 8
#: the prior uncertainty of the first sample's estimate (the measurement itself): 0.1 m/s, 2 deg/s, 2 deg
_P0 = np.array([0.1, 0.1, 0.1, *[math.radians(2.0)] * 6]) ** 2


class EstimatorSettings(BaseModel):
    """The ``[estimator]`` table of a model-based controller file (see the module doc)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool | Literal["auto"] = Field(
        "auto", description="estimate the velocities and attitude with the model as prior (false: raw measurements; "
        "auto: the estimate replaces the measurement only while the measured attitude noise exceeds auto_noise_deg)")
    auto_noise_deg: float = Field(
        0.25, gt=0, description="auto: the estimate is used while the on-line noise std of roll or pitch exceeds this (deg); "
        "rule: the comparison's pitch tolerance (COMPARISON_ANGLE_SCALES_DEG), i.e. noise as large as the error the "
        "tuned loops are held to; off again below 0.8 of it")
    noise_time_s: float = Field(30.0, gt=0, description="time constant (s) of the on-line noise and model-error estimates")
    q_min: float = Field(1e-10, gt=0, description="floor of the velocities' process variance (SI units squared)")
    angle_process_std: float = Field(1e-5, gt=0, description="floor of the kinematics' process noise per sample (rad)")
    dead_zone: float = Field(2.0, ge=0, description="adapt only when an innovation exceeds this many noise std (0: always)")
    leak_time_s: float = Field(300.0, gt=0, description="σ-modification: time constant (s) of the pull towards the identified parameters")
    bound: float = Field(0.5, gt=0, description="projection: |θ − θ₀| ≤ bound (|θ₀| + mean |θ₀| of its block)")
    freeze_on_saturation: bool = Field(False, description="no adaptation while a command is at its limit")
    guard_adaptation: bool = Field(False, description="apply the dead zone, leak and projection (false: the identifier's own BP only)")
    input_disturbance: bool = Field(False, description="offset-free: estimate an additive input disturbance d (random walk) and "
                                    "predict with command + d")
    disturbance_std: float = Field(0.002, gt=0, description="random walk of d per sample, of each input's range")


@njit(cache=True)
def _kin(phi, theta):
    """T (3, 3): Euler-angle rates from body rates (p, q, r)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct = math.cos(theta)
    if abs(ct) < 1e-3:
        ct = 1e-3 if ct >= 0 else -1e-3
    tt = math.sin(theta) / ct
    T = np.zeros((3, 3))
    T[0, 0], T[0, 1], T[0, 2] = 1.0, sf * tt, cf * tt
    T[1, 1], T[1, 2] = cf, -sf
    T[2, 1], T[2, 2] = sf / ct, cf / ct
    return T


@njit(cache=True)
def kf_step(x, P, y, fresh, prior_nu, has_prior, dt, R, Q, innov, fpf, Gd):
    """One Kalman step in place on x (n,), P (n, n), n = 9 + nd (see the module doc): predict
    (prior velocities ``prior_nu`` when ``has_prior``, else the last estimate), then the scalar
    updates of the fresh channels of ``y`` (9,) with variances ``R`` (9,). ``Q`` (n,) is the
    process variance. With nd > 0 the last nd states are input disturbances (random walks) acting
    on the velocities through ``Gd`` (6, nd), the model's one-step input sensitivity; their effect
    is already in ``prior_nu`` (the model was fed the command plus the disturbance estimate), so
    they enter the covariance only. Fills ``innov`` (9,) with the innovations (NaN where not
    fresh) and ``fpf`` (n,) with the diagonal of F P Fᵀ (the prior's variance before Q)."""
    n = x.shape[0]
    nd = n - _N
    T = _kin(x[6], x[7])
    F = np.eye(n)
    for a in range(3):
        for b in range(3):
            F[6 + a, 3 + b] = dt * T[a, b]
    for o in range(6):
        for j in range(nd):
            F[o, _N + j] = Gd[o, j]
    xa = np.zeros(3)
    for a in range(3):
        acc = 0.0
        for b in range(3):
            acc += T[a, b] * x[3 + b]
        xa[a] = x[6 + a] + dt * acc
    if has_prior:
        for i in range(6):
            x[i] = prior_nu[i]
    for a in range(3):
        x[6 + a] = xa[a]
    Pm = F @ P @ F.T
    for i in range(n):
        fpf[i] = Pm[i, i]
        Pm[i, i] += Q[i]
    for i in range(n):
        for j in range(n):
            P[i, j] = Pm[i, j]
    for c in range(_N):
        innov[c] = np.nan
        if not fresh[c]:
            continue
        e = y[c] - x[c]
        if c == _I_PSI_S:
            e = (e + math.pi) % (2.0 * math.pi) - math.pi
        innov[c] = e
        S = P[c, c] + R[c]
        if not (S > 0.0):
            continue
        K = P[:, c] / S
        for i in range(n):
            x[i] += K[i] * e
        Pc = P[c, :].copy()
        for i in range(n):
            for j in range(n):
                P[i, j] -= K[i] * Pc[j]
    # keep P symmetric against round-off
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s


@njit(cache=True)
def _noise_update(y, fresh, t, hist, thist, nh, m2, w2, R):
    """Second-difference noise estimate per channel: hist (2, 9) the last two fresh samples,
    nh (9,) their count; m2, w2 the bias-corrected EWMA's sum and weight; R (9,) the estimate."""
    for c in range(_N):
        if not fresh[c]:
            continue
        if nh[c] >= 2:
            d1 = y[c] - hist[0, c]
            d0 = hist[0, c] - hist[1, c]
            if c == _I_PSI_S:
                d1 = (d1 + math.pi) % (2.0 * math.pi) - math.pi
                d0 = (d0 + math.pi) % (2.0 * math.pi) - math.pi
            d2 = d1 - d0
            a = thist[c]
            m2[c] = (1.0 - a) * m2[c] + a * d2 * d2 / 6.0
            w2[c] = (1.0 - a) * w2[c] + a
            R[c] = m2[c] / w2[c]
        hist[1, c] = hist[0, c]
        hist[0, c] = y[c]
        nh[c] = min(nh[c] + 1, 2)


@njit(cache=True)
def _weights(fresh, t, dt, tc, last, alpha):
    for c in range(_N):
        if fresh[c]:
            gap = dt if not np.isfinite(last[c]) else max(t - last[c], 1e-6)
            alpha[c] = min(1.0, gap / tc)
            last[c] = t


@njit(cache=True)
def _match_q(innov, fresh, fpf, alpha, mi, wi, R, Q, q_min, q_angle):
    """Q̂_c = max(floor, EWMA(max(e² − (F P Fᵀ)_cc, 0)) − R̂_c) over the fresh channels."""
    for c in range(_N):
        e = innov[c]
        if fresh[c] and np.isfinite(e):
            a = alpha[c]
            mi[c] = (1.0 - a) * mi[c] + a * max(e * e - fpf[c], 0.0)
            wi[c] = (1.0 - a) * wi[c] + a
            floor = q_min if c < 6 else q_angle
            Q[c] = max(floor, mi[c] / wi[c] - R[c])


class ModelStateEstimator:
    """Kalman filter of (ν, φ, θ, ψ) with the controller's model as prior (see the module doc).

    ``update(y, fresh, prior_nu, period)`` -> the estimate (9,) in :data:`STATE_NAMES` order;
    ``estimate_measurement(m, prior)`` gives the 12-channel measurement vector with those channels
    replaced. ``fixed_noise(R, Q)`` switches the on-line noise estimates off (for known noise).
    """

    def __init__(self, settings: EstimatorSettings | None = None, dt: float = 0.1, input_range: np.ndarray | None = None):
        self.settings = settings or EstimatorSettings()
        self.dt = float(dt)
        #: with ``input_disturbance``: the inputs' ranges (identifier order) scale the disturbances' random walk
        self.nd = 3 if (self.settings.input_disturbance and input_range is not None) else 0
        self._qd = (self.settings.disturbance_std * np.asarray(input_range, dtype=float)) ** 2 if self.nd else np.zeros(0)
        self._fixed: tuple[np.ndarray, np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        n = _N + self.nd
        self.x = np.zeros(n)
        self.P = np.zeros((n, n))
        self.R = np.zeros(_N)
        self.Q = np.full(n, self.settings.q_min)
        self.Q[6:_N] = self.settings.angle_process_std ** 2
        self.Q[_N:] = self._qd
        self._Gd = np.zeros((6, self.nd))
        self._hist = np.zeros((2, _N))
        self._nh = np.zeros(_N, dtype=np.int64)
        self._m2 = np.zeros(_N)
        self._w2 = np.zeros(_N)
        self._mi = np.zeros(_N)
        self._wi = np.zeros(_N)
        self._last_fresh_t = np.full(_N, np.nan)
        self._alpha = np.zeros(_N)
        self.innov = np.full(_N, np.nan)
        self._fpf = np.zeros(n)
        self.started = False
        self.t = None

    def fixed_noise(self, R, Q) -> "ModelStateEstimator":
        """Known noise: R (9,) measurement and Q (9,) process variances, not estimated on line."""
        self._fixed = (np.asarray(R, dtype=float).copy(), np.asarray(Q, dtype=float).copy())
        self.R = self._fixed[0].copy()
        self.Q[:_N] = self._fixed[1]
        return self

    @property
    def noise_std(self) -> np.ndarray:
        """The estimated measurement noise standard deviation per channel (SI, rad)."""
        return np.sqrt(self.R)

    def observe_noise(self, y9: np.ndarray, fresh9: np.ndarray, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The on-line measurement-noise estimate's update with this sample (once per sample; done
        by :meth:`update`, or alone while the filter is not needed). Returns (y9, fresh9) checked."""
        y9 = np.asarray(y9, dtype=float)
        fresh9 = np.asarray(fresh9, dtype=np.bool_) & np.isfinite(y9)
        self._track(y9, fresh9, t)
        if self._fixed is None:
            _noise_update(y9, fresh9, 0.0, self._hist, self._alpha, self._nh, self._m2, self._w2, self.R)
        return y9, fresh9

    def restart(self) -> None:
        """The filter starts again from the next measurement (the noise estimates are kept)."""
        self.started = False

    def update(self, y9: np.ndarray, fresh9: np.ndarray, prior_nu: np.ndarray | None, t: float | None = None,
               noise_observed: bool = False) -> np.ndarray:
        if noise_observed:
            y9 = np.asarray(y9, dtype=float)
            fresh9 = np.asarray(fresh9, dtype=np.bool_) & np.isfinite(y9)
        else:
            y9, fresh9 = self.observe_noise(y9, fresh9, t)
        if not self.started:
            self.x[:_N] = np.where(np.isfinite(y9), y9, 0.0)
            self.P[:] = 0.0
            self.P[:_N, :_N] = np.diag(_P0)
            self.P[_N:, _N:] = np.diag(self._qd) * 100.0  # the disturbance's prior: 10 samples of its walk
            self.started = True
            return self.x[:_N].copy()
        has = prior_nu is not None and bool(np.all(np.isfinite(prior_nu)))
        pn = np.asarray(prior_nu, dtype=float) if has else self.x[:6].copy()
        kf_step(self.x, self.P, y9, fresh9, pn, has, self.dt, self.R, self.Q, self.innov, self._fpf, self._Gd)
        if self._fixed is None:
            # covariance matching of the process noise (the model's one-step error; for the angles
            # the kinematics' discretisation error)
            _match_q(self.innov, fresh9, self._fpf, self._alpha, self._mi, self._wi, self.R, self.Q,
                     self.settings.q_min, self.settings.angle_process_std ** 2)
        if self.nd:  # a disturbance beyond half an input's range is not a disturbance: bounded
            lim = 0.5 * np.sqrt(self._qd) / self.settings.disturbance_std
            self.x[_N:] = np.clip(self.x[_N:], -lim, lim)
        return self.x[:_N].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """The input-disturbance estimate d̂ (identifier input order; empty without ``input_disturbance``)."""
        return self.x[_N:].copy()

    def set_input_sensitivity(self, G: np.ndarray) -> None:
        """The model's one-step input sensitivity ∂ν̂(k+1)/∂τ(k) (6, nu) for the next update."""
        if self.nd:
            G = np.asarray(G, dtype=float)
            self._Gd[:] = np.where(np.isfinite(G), G, 0.0)

    def _track(self, y9, fresh9, t):
        """EWMA weights per channel: the time since the channel's last fresh sample over the time constant."""
        tt = float(t) if t is not None else (0.0 if self.t is None else self.t + self.dt)
        self.t = tt
        _weights(fresh9, tt, self.dt, self.settings.noise_time_s, self._last_fresh_t, self._alpha)

    def estimate_measurement(self, y: np.ndarray, fresh: np.ndarray, prior_nu: np.ndarray | None, t: float | None = None,
                             noise_observed: bool = False):
        """(y12, fresh12): the measurement with ν, φ, θ, ψ replaced by the estimate. The fresh flags
        are kept: the identifier treats a channel between two sensor samples as not measured (its
        own prediction, as without the estimator), which is also the estimator's prior there."""
        y = np.asarray(y, dtype=float)
        fresh = np.asarray(fresh, dtype=np.bool_)
        f9 = fresh[_IDX] if fresh.shape == (12,) else np.ones(_N, dtype=np.bool_)
        s = self.update(y[_IDX], f9, prior_nu, t, noise_observed)
        y2 = y.copy()
        y2[_IDX] = s
        y2[MEAS_INDEX["psi"]] = (s[_I_PSI_S] + math.pi) % (2 * math.pi) - math.pi
        return y2, fresh.copy()

    def innovation_significant(self, dead_zone: float) -> bool:
        """The dead zone's test: some fresh velocity innovation beyond ``dead_zone`` times the spread
        it would have with an exact model (noise plus the estimate's own uncertainty, √(R̂ + (F P Fᵀ)_ii))."""
        if dead_zone <= 0:
            return True
        e = self.innov[:6]
        sd = np.sqrt(self.R[:6] + self._fpf[:6])  # the innovation's spread if the model were exact
        ok = np.isfinite(e)
        if not ok.any():
            return False
        return bool(np.any(np.abs(e[ok]) > dead_zone * sd[ok] + 1e-12))


@njit(cache=True)
def _leak_project(PB, PB0, half, leak):
    """θ ← θ − leak (θ − θ₀), then θ ∈ [θ₀ − half, θ₀ + half]; returns how many were clipped."""
    n = 0
    for i in range(PB.shape[0]):
        v = PB[i] - leak * (PB[i] - PB0[i])
        lo = PB0[i] - half[i]
        hi = PB0[i] + half[i]
        if v < lo:
            v = lo
            n += 1
        elif v > hi:
            v = hi
            n += 1
        PB[i] = v
    return n


class AdaptationGuard:
    """Dead zone, σ-modification, projection and saturation freeze around an on-line identifier's
    packed parameters ``PB`` (adapted in place by the identifier; ``PB0`` their identified values).

    ``blocks``: (start, stop) slices of ``PB`` whose mean |θ₀| scales the projection box.
    """

    def __init__(self, PB: np.ndarray, blocks: list[tuple[int, int]], settings: EstimatorSettings, dt: float):
        self.settings = settings
        self.PB = PB
        self.PB0 = PB.copy()
        half = np.zeros_like(self.PB0)
        nz = np.abs(self.PB0[self.PB0 != 0])
        overall = float(np.mean(nz)) if nz.size else 1.0
        scale = np.full_like(self.PB0, overall)
        for a, b in blocks:
            if b > a:
                m = float(np.mean(np.abs(self.PB0[a:b])))
                # a block identified as all zeros (e.g. a residual network started at zero) gets
                # the overall scale, not a box of width zero
                scale[a:b] = m if m > 0 else overall
        half[:] = settings.bound * (np.abs(self.PB0) + scale)
        self.half = half
        self.leak = min(1.0, float(dt) / settings.leak_time_s)
        self.adapted = 0
        self.dead = 0
        self.frozen = 0
        self.clipped = 0

    def allow(self, estimator: ModelStateEstimator | None, saturated: bool) -> bool:
        """Whether the identifier may adapt at this sample (counted)."""
        if self.settings.freeze_on_saturation and saturated:
            self.frozen += 1
            return False
        if estimator is not None and not estimator.innovation_significant(self.settings.dead_zone):
            self.dead += 1
            return False
        self.adapted += 1
        return True

    def after_step(self) -> None:
        """Leak towards, and project onto the box around, the identified parameters (in place)."""
        self.clipped += _leak_project(self.PB, self.PB0, self.half, self.leak)

    def deviation(self) -> float:
        """max |θ − θ₀| / half-width of the box (≤ 1 inside)."""
        ok = self.half > 0
        return float(np.max(np.abs(self.PB - self.PB0)[ok] / self.half[ok])) if ok.any() else 0.0

    def stats(self) -> dict[str, Any]:
        return {"adapted": self.adapted, "dead_zone": self.dead, "frozen_saturated": self.frozen, "projected": self.clipped}


def parameter_blocks(oid) -> list[tuple[int, int]]:
    """(start, stop) of the blocks of an on-line identifier's packed parameters (sub-model and
    regressor scalings, centres, widths, weights), read from its packed header."""
    IB = oid._IB
    cuts = [int(IB[10]), int(IB[11]), int(IB[12]), int(IB[13]), int(IB[14]), oid._PB.shape[0]]
    return list(zip(cuts[:-1], cuts[1:]))


_I_PHI_S, _I_THETA_S = 6, 7


def switch_rule(noise_std: np.ndarray, active: bool, threshold_deg: float) -> bool:
    """``enabled = "auto"``: whether the estimate replaces the measurement at this sample. On while
    the on-line noise std of roll or pitch (:attr:`ModelStateEstimator.noise_std`, rad) exceeds
    ``threshold_deg``, off again once both are below 0.8 of it (hysteresis against chattering at
    the threshold). The attitude channels decide: they are sampled every control period, and
    their second differences barely see the feasible reference's manoeuvres (the heading's do, in
    the turns). With navigation-grade sensors (0.1 deg) the measurement is used raw: there the
    estimate leans on the model's error more than it removes noise."""
    sd = math.degrees(max(float(noise_std[_I_PHI_S]), float(noise_std[_I_THETA_S])))
    if active:
        return sd > 0.8 * threshold_deg
    return sd > threshold_deg


# ----------------------------------------------------------------------------- water current


class CurrentSettings(BaseModel):
    """The ``[current]`` table of a model-based controller file (:class:`CurrentEstimator`)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool | Literal["auto"] = Field(
        "auto", description="estimate the water current and feed the model water-relative velocities (false: never; "
        "auto: only while the estimated current is significant, current_switch_rule)")
    threshold_m_s: float = Field(
        0.0, ge=0, description="auto: on while |current| exceeds this (m/s) and is significant; off below 0.8 of it. "
        "0: the half-width of the sway range the model was trained on (a current below it keeps the crabbing "
        "vehicle's over-ground sway inside the model's domain)")
    significance: float = Field(3.0, gt=0, description="auto: the estimate must also differ from zero by this many of its "
                                "own std (Mahalanobis distance)")
    drift_m_s: float = Field(0.1, gt=0, description="random walk of the current: this much change (m/s) ...")
    drift_time_s: float = Field(600.0, gt=0, description="... over this time (s); [choice: a tidal current's rate of change]")
    prior_m_s: float = Field(0.5, gt=0, description="prior std of each horizontal component (m/s)")
    noise_time_s: float = Field(30.0, gt=0, description="time constant (s) of the innovations' variance estimate")
    applied: tuple[Literal["u", "v", "w"], ...] = Field(
        ("v", "w"), min_length=1, description="body velocities fed to the model through the water (the others over ground) "
        "[choice: not the surge — on the first leg the along-track component is not yet observed, and a vehicle "
        "holding its ground speed upstream flies faster through the water than the model was trained on]")
    channels: tuple[Literal["u", "v", "w"], ...] = Field(
        ("v",), min_length=1, description="body velocities whose innovations measure the current [choice: sway only; "
        "surge responds to a velocity offset on the time scale of minutes, so its innovation says little about the "
        "current and much about the surge model's error]")


def body_from_ned(phi: float, theta: float, psi: float) -> np.ndarray:
    """R(Θ)ᵀ (3, 3): body-frame components of a NED vector (zyx Euler angles)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    R = np.array([[cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st],
                  [sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf],
                  [-st, ct * sf, ct * cf]])
    return R.T


_I_UVW = np.array([MEAS_INDEX[n] for n in ("u", "v", "w")], dtype=np.int64)
_I_NU6 = np.array([MEAS_INDEX[n] for n in NU_NAMES], dtype=np.int64)
_I_ANG = np.array([MEAS_INDEX[n] for n in ("phi", "theta", "psi")], dtype=np.int64)


def current_switch_rule(c: np.ndarray, P: np.ndarray, active: bool, threshold: float, significance: float) -> bool:
    """``enabled = "auto"``: on once |ĉ| exceeds ``threshold`` and ĉ differs from zero by
    ``significance`` of its own std (Mahalanobis distance √(ĉᵀ P⁻¹ ĉ): a component not yet
    observed, e.g. the along-track one before the first turn, does not hold the switch back);
    off again below 0.8 ``threshold`` (hysteresis)."""
    mag = math.hypot(float(c[0]), float(c[1]))
    if active:
        return mag > 0.8 * threshold
    if mag <= threshold:
        return False
    try:
        d2 = float(c @ np.linalg.solve(P, c))
    except np.linalg.LinAlgError:
        return False
    return d2 > significance ** 2


@njit(cache=True)
def current_filter_step(y, fresh, t, pred, has_pred, iang, iuvw, inu, rows, c, P, mz, st, q_rate, noise_time, dt, r_floor,
                        o_k, nu_w):
    """One sample of :class:`CurrentEstimator` in place: at a fresh DVL reading (``fresh`` at
    ``iuvw``) with a water-model prediction ``pred`` (6,), the Kalman update of c (2,), P (2, 2)
    from the sway (``rows`` of u, v, w) measurement z = ν_m − ν̂_r, H = [R(Θ)ᵀ]_rows, the residuals'
    variance a bias-corrected EWMA (``mz``, weight ``st[0]``; floor ``r_floor``); ``st[1]`` the
    time of the last reading, ``st[2]`` whether there was one. Fills ``o_k`` (3,) = R(Θ)ᵀ c and the
    water model's inputs ``nu_w`` (6,): measured where fresh, the surge corrected by ``o_k``, sway
    and heave NaN (its own). Returns 1 when the filter updated."""
    cf, sf = math.cos(y[iang[0]]), math.sin(y[iang[0]])
    ct, stt = math.cos(y[iang[1]]), math.sin(y[iang[1]])
    cp, sp = math.cos(y[iang[2]]), math.sin(y[iang[2]])
    Rt = np.empty((3, 2))  # body (u, v, w) from NED (N, E)
    Rt[0, 0], Rt[0, 1] = cp * ct, sp * ct
    Rt[1, 0], Rt[1, 1] = -sp * cf + cp * stt * sf, cp * cf + sf * stt * sp
    Rt[2, 0], Rt[2, 1] = sp * sf + cp * cf * stt, -cp * sf + stt * sp * cf
    dvl = True
    for j in range(3):
        if not fresh[iuvw[j]] or not np.isfinite(y[iuvw[j]]):
            dvl = False
    updated = 0
    if dvl and has_pred:
        gap = dt if st[2] == 0.0 else max(t - st[1], dt)
        nr = rows.shape[0]
        H = np.empty((nr, 2))
        r = np.empty(nr)
        a = min(1.0, gap / noise_time)
        st[0] = (1.0 - a) * st[0] + a
        for i in range(nr):
            j = rows[i]
            H[i, 0], H[i, 1] = Rt[j, 0], Rt[j, 1]
            r[i] = y[iuvw[j]] - pred[j] - (H[i, 0] * c[0] + H[i, 1] * c[1])
            mz[i] = (1.0 - a) * mz[i] + a * r[i] * r[i]
        q = q_rate * gap
        Pm = P.copy()
        Pm[0, 0] += q
        Pm[1, 1] += q
        HP = H @ Pm
        S = HP @ H.T
        for i in range(nr):
            S[i, i] += max(mz[i] / st[0], r_floor[rows[i]])
        K = np.linalg.solve(S, HP).T  # P Hᵀ S⁻¹ (S symmetric)
        c += K @ r
        Pn = Pm - K @ HP
        P[0, 0], P[1, 1] = Pn[0, 0], Pn[1, 1]
        P[0, 1] = P[1, 0] = 0.5 * (Pn[0, 1] + Pn[1, 0])
        updated = 1
    if dvl:
        st[1] = t
        st[2] = 1.0
    for j in range(3):
        o_k[j] = Rt[j, 0] * c[0] + Rt[j, 1] * c[1]
    for j in range(6):
        nu_w[j] = y[inu[j]] if fresh[inu[j]] else np.nan
    nu_w[0] -= o_k[0]
    nu_w[1] = np.nan
    nu_w[2] = np.nan
    return updated


class CurrentEstimator:
    """The horizontal water current in NED, c = (c_N, c_E), estimated through the controller's own model.

    The plant's velocities, and what the DVL measures (bottom track), are over ground, ν = ν_r +
    R(Θ)ᵀ c; the identified model knows only motion through still water (it was trained there).
    A copy of the model as identified (not adapted; the *water model*) simulates the vehicle's
    sway through the water: every sample it is fed the applied commands, the measured rates
    (p, q, r: a uniform current does not change them) and the surge corrected by the estimate,
    u_m − (R(Θ)ᵀ ĉ)_u, while its sway (and heave) run free — never reset by the DVL, whose sway is
    over ground. At each fresh DVL reading the sway the DVL measures minus the water model's is
    the current's cross component at this heading plus the model's error,

        z = v_m − v̂_r = [R(Θ)ᵀ]_v c + e,      [R(Θ)ᵀ]_v ≈ (−sin ψ, cos ψ),

    a linear measurement of c whose direction turns with the heading: the path's turns make both
    components observable, and a body-fixed error of the model's sway maps into c with a
    direction that turns too, so it averages out over the legs. A Kalman filter on c, a random
    walk (``drift_m_s`` per ``drift_time_s``), gives ĉ and its covariance; the measurement's
    variance is estimated on line (bias-corrected EWMA of the residuals, ``noise_time_s``; floor:
    the variance of a uniform spread over the trained sway range). [choice: sway only — surge responds to
    thrust on the time scale of minutes and its model error is as large as the current; the
    vehicle's own sway through the water is small and well identified]
    """

    def __init__(self, settings: CurrentSettings, dt: float, state_lo: np.ndarray, state_hi: np.ndarray):
        self.settings = settings
        self.dt = float(dt)
        self.lo = np.asarray(state_lo, dtype=float)[:3]
        self.hi = np.asarray(state_hi, dtype=float)[:3]
        sway = 0.5 * float(self.hi[1] - self.lo[1])
        self.threshold = float(settings.threshold_m_s if settings.threshold_m_s > 0 else sway)
        self._rows = np.array([("u", "v", "w").index(c) for c in settings.channels], dtype=np.int64)
        self._applied = np.array([n in settings.applied for n in ("u", "v", "w")], dtype=float)
        self._q_rate = settings.drift_m_s ** 2 / settings.drift_time_s  # random walk's variance per second
        self._all_fresh = np.ones(12, dtype=np.bool_)
        self._nan6 = np.full(6, np.nan)
        self._zero3 = np.zeros(3)
        #: floor of the residuals' variance: the variance of a uniform spread over the trained range
        #: [choice: the model's sway error is taken as no smaller than the sway it was trained on;
        #: a smaller floor let the filter read the along-track component from the few degrees of
        #: heading wander on a straight leg (a floor of (a tenth of the half-width)²: |ĉ| up to 0.32 m/s
        #: in still water and a switch-on, on the replayed nominal log of tests/test_current_estimate.py)]
        self._r_floor = (0.5 * (self.hi - self.lo)) ** 2 / 3.0
        self.model = None
        self.reset()

    def bind(self, template) -> None:
        """The water model: a fresh on-line copy of the model as identified (``CoupledIdentifier``)."""
        from hnfn_auv.ident.identifier import OnlineIdentifier

        self.model = OnlineIdentifier(template.copy())

    def reset(self) -> None:
        self.c = np.zeros(2)
        self.P = np.eye(2) * self.settings.prior_m_s ** 2
        self._mz = np.zeros(self._rows.size)
        self._st = np.zeros(3)  # the residual EWMA's weight, the last DVL reading's time, whether there was one
        self._o_k = np.zeros(3)
        self._nu_w = np.zeros(6)
        self._pending: tuple | None = None  # this sample's water-model inputs until the command is known
        self._started = False
        self.active = self.settings.enabled is True
        self.switch_ons = 0
        self.active_samples = 0
        self.updates = 0
        self.o = np.zeros(3)
        if self.model is not None:
            self.bind(self.model.model)

    def offset(self) -> np.ndarray:
        """o (3,): the body-frame current (u, v, w) subtracted from the measured velocities (zeros while off)."""
        return self.o

    def update(self, y: np.ndarray, fresh: np.ndarray, t: float, aux_index: np.ndarray) -> np.ndarray:
        """One sample before the controller's model observes it: the filter update (at a fresh DVL
        reading, compiled :func:`current_filter_step`) and the switch. Returns y (12,) with the
        ``applied`` velocities water-relative by the estimate while on (``y`` itself while off)."""
        s = self.settings
        y = np.asarray(y, dtype=float)
        fresh = np.asarray(fresh, dtype=np.bool_) if np.shape(fresh) == (12,) else self._all_fresh
        wm = self.model
        has = wm is not None and wm.has_state
        pred = wm.prediction if has else self._nan6
        self.updates += current_filter_step(y, fresh, float(t), pred, has, _I_ANG, _I_UVW, _I_NU6, self._rows, self.c, self.P,
                                            self._mz, self._st, self._q_rate, s.noise_time_s, self.dt, self._r_floor,
                                            self._o_k, self._nu_w)
        if s.enabled == "auto":
            was = self.active
            self.active = current_switch_rule(self.c, self.P, was, self.threshold, s.significance)
            if self.active and not was:
                self.switch_ons += 1
        if wm is not None and not self._started and np.all(np.isfinite(y[_I_NU6])):
            # the water model starts from the measurement, its sway and heave at rest (the prior)
            y0 = y[_I_NU6].copy()
            y0[1:3] = 0.0
            wm.reset(y0, y[aux_index] if aux_index.size and np.all(np.isfinite(y[aux_index])) else None)
            self._started = True
        a_m = None
        if aux_index.size:
            a_m = np.where(fresh[aux_index], y[aux_index], np.nan)
        self._pending = (self._nu_w.copy(), a_m)
        if not self.active:
            self.o = self._zero3
            return y
        self.active_samples += 1
        self.o = self._o_k * self._applied
        y2 = y.copy()
        y2[_I_UVW] -= self.o
        return y2

    def set_command(self, tau: np.ndarray) -> None:
        """The applied command (identifier order): the water model steps with this sample's inputs."""
        if self.model is None or self._pending is None:
            return
        nu, a_m = self._pending
        self.model.step(np.asarray(tau, dtype=float), nu, a_meas=a_m, adapt=False, sensitivity=False)
        self._pending = None

    def stats(self) -> dict[str, Any]:
        return {"current_switch_ons": self.switch_ons, "current_active_samples": self.active_samples,
                "current_estimate_ne": [float(self.c[0]), float(self.c[1])],
                "current_std": math.sqrt(max(float(np.max(np.linalg.eigvalsh(self.P))), 0.0)),
                "current_threshold": self.threshold, "current_updates": self.updates}


class ControllerEstimation:
    """What a model-based controller adds for the estimator and the adaptation guard: replace the
    measurement by the estimate before the controller uses it, and gate the identifier's learning.

    ``reset(predictor)`` after the predictor's reset (the guard binds to the fresh identifier's
    parameters); ``measurement(m, predictor)`` -> the estimated :class:`Measurement`;
    ``learn(predictor, tau, cmin, cmax)`` feeds the identifier the applied command, adapting
    only where the guard allows, then leaks and projects its parameters.
    """

    def __init__(self, settings: EstimatorSettings, dt: float, input_range: np.ndarray | None = None,
                 current: CurrentSettings | None = None, state_domain: tuple[np.ndarray, np.ndarray] | None = None,
                 fallback: bool = True):
        self.settings = settings
        #: outside the model's velocity range, plan with the measured velocities held (:meth:`prediction`)
        self.fallback = bool(fallback)
        self.dt = float(dt)
        #: the body velocities' range the model was trained on (lo, hi), (6,) each, NU_NAMES order
        self.state_lo, self.state_hi = (np.full(6, -np.inf), np.full(6, np.inf)) if state_domain is None else state_domain
        #: the water-current estimate (:class:`CurrentEstimator`), or None when disabled (or the model reads no velocity)
        self.current = (CurrentEstimator(current, dt, self.state_lo, self.state_hi)
                        if current is not None and current.enabled is not False and np.all(np.isfinite(self.state_hi[:3])) else None)
        self._o6 = np.zeros(6)
        self.outside_domain = 0
        self.at_domain_limit = 0
        self.outside = False
        self.fallback_samples = 0
        self.estimator = ModelStateEstimator(settings, dt, input_range) if settings.enabled else None
        #: ``enabled = "auto"``: the filter always runs (its noise estimates too); its estimate is used
        #: only while ``active`` (switch_rule)
        self.auto = settings.enabled == "auto"
        self.active = self.estimator is not None and not self.auto
        self.active_samples = 0
        self.guard: AdaptationGuard | None = None
        self._zero = np.zeros(0 if input_range is None else len(input_range))

    def disturbance(self) -> np.ndarray:
        """d̂ to add to the commands the model is fed (identifier order; zeros when not estimated)."""
        e = self.estimator
        return e.disturbance if (e is not None and e.nd) else self._zero

    def reset(self, predictor) -> None:
        if self.estimator is not None:
            self.estimator.reset()
        if self.current is not None:
            self.current.bind(predictor.template)
            self.current.reset()
        self._o6 = np.zeros(6)
        self.outside_domain = 0
        self.at_domain_limit = 0
        self.outside = False
        self.fallback_samples = 0
        self.active = self.estimator is not None and not self.auto
        self.active_samples = 0
        self.guard = None
        if self.settings.guard_adaptation and predictor.adapt:
            oid = predictor.online
            self.guard = AdaptationGuard(oid._PB, parameter_blocks(oid), self.settings, self.dt)

    def measurement(self, m, predictor):
        if self.estimator is None:
            return m
        from hnfn_auv.control.base import Measurement

        oid = predictor.online
        prior = self.over_ground(oid.prediction) if oid._has_prev else None
        if self.estimator.nd and oid._has_prev:
            self.estimator.set_input_sensitivity(oid.sensitivity())
        est = self.estimator
        if self.auto:
            # the noise estimate every sample; the filter only while the rule asks for it (restarted
            # from the measurement when it is switched on: a quarter of the step time saved otherwise)
            fresh = np.asarray(m.fresh, dtype=np.bool_)
            est.observe_noise(np.asarray(m.y, dtype=float)[_IDX], fresh[_IDX] if fresh.shape == (12,) else np.ones(_N, dtype=np.bool_), m.t)
            was = self.active
            self.active = switch_rule(est.noise_std, was, self.settings.auto_noise_deg)
            if not self.active:
                return m
            if not was:
                est.restart()
        y2, f2 = est.estimate_measurement(m.y, m.fresh, prior, m.t, noise_observed=self.auto)
        self.active_samples += 1
        return Measurement(m.t, y2, f2)

    def water_relative(self, m, predictor):
        """The measurement the model observes: with the current estimate switched on, the body
        velocities through the water, ν_m − R(Θ)ᵀ ĉ (:class:`CurrentEstimator`); else ``m``."""
        cur = self.current
        if cur is not None:
            from hnfn_auv.control.base import Measurement

            y2 = cur.update(m.y, m.fresh, m.t, predictor._i_aux)
            self._o6[:3] = cur.offset()
            if cur.active:
                m = Measurement(m.t, y2, m.fresh)
        nu = np.asarray(m.y, dtype=float)[_I_NU6]
        # outside by more than 3 std of the measurement noise (the on-line estimate): a noisy
        # reading near the edge is not a state outside the range
        margin = 3.0 * self.estimator.noise_std[:6] if self.estimator is not None else 0.0
        self.outside = bool(((nu < self.state_lo - margin) | (nu > self.state_hi + margin)).any())
        self.outside_domain += int(self.outside)
        return m

    def prediction(self, nu_hat: np.ndarray, m) -> np.ndarray:
        """The body velocities a controller plans with, (H, 6) over ground: the model's rollout
        (:meth:`over_ground`), or, while the velocities the model observes lie outside the range it
        was trained on by more than 3 std of their measurement noise (:attr:`outside`, set by
        :meth:`water_relative`), the measured velocities held
        over the horizon — the fallback: there the model's free response is meaningless (its
        regressors sit at their clip, its predictions at the guard), so the controller runs its own
        law on a constant-velocity prediction with the last trusted input responses."""
        if self.outside and self.fallback:
            self.fallback_samples += 1
            return np.broadcast_to(np.asarray(m.y, dtype=float)[_I_NU6], nu_hat.shape).copy()
        return self.over_ground(nu_hat)

    def over_ground(self, nu: np.ndarray) -> np.ndarray:
        """Body velocities predicted through the water (…, 6) back over ground (the loops' surge is
        over ground): + R(Θ)ᵀ ĉ, held over a horizon; ``nu`` itself while the current is off."""
        if self.current is None or not self.current.active:
            return nu
        return nu + self._o6

    def learn(self, predictor, tau: np.ndarray, cmin: np.ndarray, cmax: np.ndarray) -> None:
        """Feed the identifier the applied command (plus the disturbance estimate, if any)."""
        d = self.disturbance()
        tau_m = tau + d if d.size else tau
        if self.current is not None:
            self.current.set_command(tau_m)
        span = 1e-6 * (cmax - cmin)
        saturated = bool(((tau <= cmin + span) | (tau >= cmax - span)).any())
        self.at_domain_limit += int(saturated)
        if self.guard is None:
            predictor.learn(tau_m)
            return
        allow = self.guard.allow(self.estimator, saturated)
        predictor.learn(tau_m, adapt=allow)
        if allow:
            self.guard.after_step()

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.estimator is not None:
            out["estimate_used_samples"] = self.active_samples
        if self.guard is not None:
            out.update({f"adaptation_{k}": v for k, v in self.guard.stats().items()})
        if self.current is not None:
            out.update(self.current.stats())
        out["outside_state_domain_samples"] = self.outside_domain
        out["fallback_samples"] = self.fallback_samples
        out["at_command_limit_samples"] = self.at_domain_limit
        return out
