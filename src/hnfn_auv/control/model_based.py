"""Model-based controllers over the identified HNFN model: the shared predictor and the 2-DOF controller.

Both controllers here and in :mod:`hnfn_auv.control.mpc` own an on-line HNFN identifier
(:class:`hnfn_auv.ident.identifier.OnlineIdentifier`), feed it the measurements and their own
commands every sample (so the model adapts on line, as in the adaptive HNFN autopilot), and use
it as a *predictor*:

- :class:`HNFNPredictor` rolls the identified model forward from the **latest measurement**
  (the velocities not measured at this sample are the model's own, as in the SSPM) under a
  given input sequence, without adapting and without touching the running identifier's state;
  the first sample's input sensitivity dν̂(k+1)/dτ(k) is the identifier's analytic one, the
  later samples' responses are directional derivatives of the same compiled rollout.
- the loop outputs (along-track position relative to the target, pitch θ, heading ψ) follow
  from the predicted body velocities through the kinematics (trapezoidal integration, roll and
  pitch held at their measured values over the horizon).

``hnfn_2dof`` (:class:`HNFN2DOF`): an inverse-model feed-forward plus feedback. Per sample it
takes a regularised Newton step on the HNFN prediction, from the previous command, so that the
loop rates (u, θ̇, ψ̇) predicted m samples ahead (input held; m per loop, ``coincidence``) equal

    w_target = w_ref(k+m) + kp ∘ ê(k+m) + ki ∘ ∫e dt,

w_ref the reference's rates (the feed-forward: the reference's next state, from the preview),
ê(k+m) the predicted loop error at k+m (proportional feedback through the model) and ∫e the
integral of the measured error (feedback against model error). The Newton step is linear in
the target, so the command splits exactly into a feed-forward part (target w_ref) and a
feedback part (the kp, ki terms): :meth:`HNFN2DOF.feedforward`, :meth:`HNFN2DOF.feedback`. The 3 × 3 step
solves (JᵀWJ + λ diag(1/range²)) δ = JᵀW (w_target − ŵ), J = ∂w(k+m)/∂τ: a MIMO inverse,
so loops are tied to actuators only through the identifier's named inputs.

Controller files (``type = "hnfn_2dof"``)::

    type = "hnfn_2dof"
    identifier = "model_extended.json"   # `hnfn-auv identify-paper --out DIR` (DIR/model_<set>.json)
                                         # or `hnfn-auv reproduce` (DIR/stages/identifier_<set>.json)
    adapt_model = true
    coincidence = [8, 3, 3]              # surge, pitch, yaw: samples ahead
    kp = [0.2, 1.5, 1.5]                 # (1/s)
    ki = [0.01, 0.02, 0.02]              # (1/s^2)
    newton_fraction = 0.5                # of the Newton step per sample (1: deadbeat)

    [supervisor]                         # control/supervisor.py: outside the model's trusted domain,
    enabled = true                       # hand over (bumpless) to a feedback fallback on the same inputs
    fallback = "pid"                     # a shipped name or a controller file
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from hnfn_auv.control.base import (
    MEAS_INDEX,
    ControllerContext,
    ControllerFileError,
    Measurement,
    Reference,
    format_validation_error,
    register_controller_type,
    wrap_pi,
)
from hnfn_auv.control.estimation import ControllerEstimation, CurrentSettings, EstimatorSettings
from hnfn_auv.control.backbone import BackboneAdaptationSettings
from hnfn_auv.control.supervisor import SupervisorSettings
from hnfn_auv.control.kernels import preview_horizon
from hnfn_auv.vehicle.sensors import NU_NAMES

__all__ = [
    "LOOPS",
    "HNFNPredictor",
    "HNFN2DOF",
    "ModelBasedSettings",
    "TwoDOFSettings",
    "build_hnfn_2dof",
    "hnfn_2dof_from_config",
    "load_online_identifier",
    "loop_rate_matrix",
    "reference_horizon",
    "TWO_DOF_BOUNDS",
    "write_controller_file",
]

LOOPS = ("surge", "pitch", "yaw")
_I_NU = np.array([MEAS_INDEX[n] for n in NU_NAMES])
_I_PHI, _I_THETA, _I_PSI = MEAS_INDEX["phi"], MEAS_INDEX["theta"], MEAS_INDEX["psi"]


# ----------------------------------------------------------------------------------- kernels


@njit(cache=True)
def _trust_update(G, C, G_good, eff_ref, lead, G_norm, G_best):
    """The trust check of :meth:`_ModelBased._trusted` in place; returns the number of inputs
    whose response was replaced (by the trusted one of largest effectiveness, ``G_best``)."""
    H, ny, nu = G.shape
    nl = C.shape[0]
    bad = 0
    for i in range(nu):
        eff = np.zeros(nl)
        for l in range(nl):
            acc = 0.0
            for h in range(H):
                for o in range(ny):
                    acc += C[l, o] * G[h, o, i]
            eff[l] = acc
        e_now = eff[lead[i]]
        ok = np.isfinite(e_now) and e_now * eff_ref[lead[i], i] > 0.0 and abs(e_now) >= 0.01 * G_norm[i]
        if ok:
            best = abs(e_now) >= G_norm[i]
            if best:
                G_norm[i] = abs(e_now)
            for l in range(nl):
                eff_ref[l, i] = eff[l]
            for h in range(H):
                for o in range(ny):
                    G_good[h, o, i] = G[h, o, i]
                    if best:
                        G_best[h, o, i] = G[h, o, i]
        else:
            bad += 1
            for h in range(H):
                for o in range(ny):
                    G_good[h, o, i] = G_best[h, o, i]
    return bad


@njit(cache=True)
def _two_dof_core(nu_hat, G, C, zr, wr, rows, dt, par, vec, integral, out, J):
    """par (7, 3): loop-rate weights, input regularisation, kp, ki, cmin, cmax, Newton fraction;
    vec (4, 3): z0, w0, e_now, tau0; out (6, 3) receives tau, d_ff, d_fb, w_hat, w_at, e_pred."""
    wt, reg, kp, ki, cmin, cmax = par[0], par[1], par[2], par[3], par[4], par[5]
    alpha = par[6, 0]
    z0, w0, e_now, tau0 = vec[0], vec[1], vec[2], vec[3]
    tau, d_ff, d_fb = out[0], out[1], out[2]
    w_hat, w_at, e_pred = out[3], out[4], out[5]
    _two_dof_body(nu_hat, G, C, z0, w0, zr, wr, rows, dt, wt, reg, kp, ki, integral, tau0, cmin, cmax, e_now, tau, d_ff, d_fb, J,
                  w_hat, w_at, e_pred, alpha)


@njit(cache=True)
def _two_dof_body(nu_hat, G, C, z0, w0, zr, wr, rows, dt, wt, reg, kp, ki, integral, tau0, cmin, cmax, e_now, tau, d_ff, d_fb, J,
                  w_hat, w_at, e_pred, alpha):
    """The 2-DOF step after the rollout (see :class:`HNFN2DOF`): integrate the loops, the 3 × 3
    regularised Newton step split into feed-forward and feedback, clipping, and the integral
    with conditional anti-windup (updated in place). Fills tau, d_ff, d_fb, J."""
    m = nu_hat.shape[0]
    nu = tau0.shape[0]
    W = np.empty((m, 3))
    for j in range(m):
        for l in range(3):
            acc = 0.0
            for o in range(6):
                acc += C[l, o] * nu_hat[j, o]
            W[j, l] = acc
    z = z0.copy()
    for j in range(m):
        for l in range(3):
            wp = w0[l] if j == 0 else W[j - 1, l]
            z[l] += 0.5 * dt * (wp + W[j, l])
            if l == 0:
                z[l] -= dt * wr[j, 0]
            if rows[l] == j:
                w_hat[l] = W[j, l]
                w_at[l] = wr[j, l]
                e_pred[l] = zr[j, l] - z[l]
    for l in range(3):
        for i in range(nu):
            acc = 0.0
            for o in range(6):
                acc += C[l, o] * G[rows[l], o, i]
            J[l, i] = acc
    A = np.empty((nu, nu))
    B = np.empty((nu, 3))
    for i in range(nu):
        for q in range(nu):
            acc = 0.0
            for l in range(3):
                acc += J[l, i] * wt[l] * J[l, q]
            A[i, q] = acc + (reg[i] if i == q else 0.0)
        for l in range(3):
            B[i, l] = J[l, i] * wt[l]
    K = alpha * np.linalg.solve(A, B)  # δτ = K (w_target − ŵ), a fraction alpha of the Newton step
    r_ff = w_at - w_hat
    r_fb = kp * e_pred + ki * integral
    ok = True
    for i in range(nu):
        a = 0.0
        b = 0.0
        for l in range(3):
            a += K[i, l] * r_ff[l]
            b += K[i, l] * r_fb[l]
        d_ff[i] = a
        d_fb[i] = b
        tau[i] = tau0[i] + a + b
        if not np.isfinite(tau[i]):
            ok = False
    if not ok:
        for i in range(nu):
            tau[i] = tau0[i]
    grow = e_now * dt
    for i in range(nu):
        free = tau[i]
        tau[i] = min(max(tau[i], cmin[i]), cmax[i])
        if tau[i] != free:
            # an actuator at its limit freezes the integral of the loop that drives it most,
            # while that integral pushes further into the limit
            lbest = 0
            for l in range(1, 3):
                if abs(K[i, l] * ki[l]) > abs(K[i, lbest] * ki[lbest]):
                    lbest = l
            if K[i, lbest] * ki[lbest] * grow[lbest] * (free - tau[i]) > 0.0:
                grow[lbest] = 0.0
    for l in range(3):
        integral[l] += grow[l]


# ----------------------------------------------------------------------------------- predictor


def load_online_identifier(identifier: Any, where: str = "identifier"):
    """An :class:`~hnfn_auv.ident.identifier.OnlineIdentifier` from a model file path, a fitted
    ``CoupledIdentifier`` or an ``OnlineIdentifier`` (its model is copied: the caller's object
    is never adapted)."""
    from hnfn_auv.ident.identifier import CoupledIdentifier, OnlineIdentifier

    if isinstance(identifier, (str, Path)):
        try:
            return OnlineIdentifier.load(identifier)
        except (ValueError, FileNotFoundError, KeyError, TypeError, OSError) as exc:
            raise ControllerFileError(f"{where}: {exc}") from None
    if isinstance(identifier, OnlineIdentifier):
        return OnlineIdentifier(identifier.model.copy())
    if isinstance(identifier, CoupledIdentifier):
        return identifier.online()
    raise TypeError(f"{where}: expected an identifier model file, a CoupledIdentifier or an OnlineIdentifier, got {type(identifier).__name__}")


class HNFNPredictor:
    """An on-line HNFN identifier used as a predictor by a controller.

    ``observe(measurement)`` takes the latest measurement; ``rollout``/``responses`` predict
    from it (no adaptation, the identifier's state untouched); ``learn(tau)`` then feeds the
    identifier the applied command (in the identifier's input order) and the measurement,
    which adapts the model (if ``adapt``) and advances its state, exactly as the adaptive HNFN
    autopilot does.
    """

    def __init__(self, identifier, output_names: Sequence[str], adapt: bool = True, where: str = "identifier",
                 restart_gain: float = 1.0, step_limit: float | None = None, backbone=None):
        self.online = load_online_identifier(identifier, where)
        if step_limit is not None:  # the on-line learning's step bound (OnlineIdentifier.step_limit)
            self.online.step_limit = step_limit
        #: 1: every rollout restarts from the measured velocities; < 1: from the model's prediction
        #: corrected by this fraction of the innovation (a fixed-gain observer against sensor noise)
        self.restart_gain = float(restart_gain)
        self.template = self.online.model.copy()  # the model as loaded: reset() starts from it
        self.adapt = bool(adapt)
        self.where = where
        names = tuple(self.online.input_names)
        out = tuple(output_names)
        if sorted(names) != sorted(out):
            raise ControllerFileError(f"{where}: the identifier's inputs {names} do not match the vehicle's inputs {out}")
        if tuple(self.online.output_names) != NU_NAMES:
            raise ControllerFileError(f"{where}: the identifier predicts {tuple(self.online.output_names)}; expected the body velocities {NU_NAMES}")
        #: perm[i] = position in the controller's output order of the identifier's input i
        self.perm = np.array([out.index(n) for n in names])
        self.aux = tuple(self.online.aux_names)
        self._i_aux = np.array([MEAS_INDEX[a] for a in self.aux], dtype=np.int64)
        self.nu = len(names)
        #: RLS on the backbone's effectiveness, own dynamics and bias (control/backbone.py), or None
        self.backbone = None
        if backbone is not None and backbone.enabled:
            from hnfn_auv.control.backbone import BackboneRLS

            self.backbone = BackboneRLS(backbone, self.online.model, self.online.model.dt)
        #: the offset-free increment offsets (control/backbone.py IncrementOffset), or None
        self.offset = None
        if backbone is not None and backbone.offset_outputs:
            from hnfn_auv.control.backbone import IncrementOffset

            self.offset = IncrementOffset(backbone, self.online.model, self.online.model.dt)
        self._bind()

    def _bind(self) -> None:
        self._started = False
        self._y0 = np.full(6, np.nan)
        self._ym = np.full(6, np.nan)
        self._a0 = np.full(len(self.aux), np.nan)
        if self.backbone is not None:
            self.backbone.bind(self.online)
        if self.offset is not None:
            self.offset.bind(self.online)

    def input_domain(self) -> tuple[np.ndarray, np.ndarray]:
        """Per identifier input, the range the model was trained on (the normalised regressor's
        clip range ±x_clip, intersected over the sub-models that read the input at any lag);
        outside it the model is flat in that input."""
        return self._domain(tuple(self.template.input_names))

    def state_domain(self) -> tuple[np.ndarray, np.ndarray]:
        """Per body velocity (``NU_NAMES``), the range the model was trained on, as for the inputs
        (infinite for a velocity no sub-model reads)."""
        return self._domain(NU_NAMES)

    def _domain(self, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        m = self.template
        lo = np.full(len(names), -np.inf)
        hi = np.full(len(names), np.inf)
        for sm, mod in zip(m.submodels, m.models_):
            xo, xs = np.ravel(mod.x_offset_), np.ravel(mod.x_scale_)
            for q, r in enumerate(sm.regressors):
                base = r.split("@", 1)[0]
                if base in names and m.x_clip > 0:
                    i = names.index(base)
                    lo[i] = max(lo[i], xo[q] - m.x_clip * abs(xs[q]))
                    hi[i] = min(hi[i], xo[q] + m.x_clip * abs(xs[q]))
        return lo, hi

    def __getstate__(self):
        # the on-line identifier keeps views into its packed buffers, which pickling would turn
        # into copies: a pickled predictor carries the model as loaded and rebuilds the rest
        d = dict(self.__dict__)
        d.pop("online", None)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self.reset()

    def reset(self) -> None:
        """Back to the model as loaded (adaptation of an earlier run forgotten)."""
        from hnfn_auv.ident.identifier import OnlineIdentifier

        self.online = OnlineIdentifier(self.template.copy())
        self._bind()

    def observe(self, m: Measurement) -> None:
        y = np.asarray(m.y, dtype=float)
        fresh = np.asarray(m.fresh, dtype=bool)
        nu = y[_I_NU]
        a = y[self._i_aux] if self.aux else np.zeros(0)
        if not self._started:
            self.online.reset(nu, a if self.aux else None)
            self._started = True
        self._ym = np.where(fresh[_I_NU], nu, np.nan) if fresh.shape == (12,) else nu.copy()
        self._a0 = np.where(fresh[self._i_aux], a, np.nan) if (self.aux and fresh.shape == (12,)) else a.copy()
        if self.offset is not None and self.adapt:  # the offsets, then the backbone learn before this sample's predictions
            self.offset.update(self.online, self._ym)
        if self.backbone is not None and self.adapt:
            self.backbone.update(self.online, self._ym)
        L = self.restart_gain
        if L < 1.0 and self.online.has_state:  # an observer: the model's prediction corrected by L × the innovation
            pred = self.online.prediction
            self._y0 = pred + L * (self._ym - pred)
        else:
            self._y0 = self._ym

    def backbone_stats(self) -> dict[str, Any]:
        """Counts of the backbone adaptation (empty without it)."""
        return {**({} if self.backbone is None else self.backbone.stats()), **({} if self.offset is None else self.offset.stats())}

    def rollout(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ν̂(k+1..k+H) (H, 6) under ``tau`` (H, nu, identifier order), and dν̂(k+1)/dτ(k) (6, nu)
        (:meth:`OnlineIdentifier.rollout` from the observed measurement)."""
        nu, sens = self.online.rollout(tau, self._y0, self._a0)
        return (nu if self.offset is None else self.offset.correct(nu)), sens

    def responses(self, tau: np.ndarray, h: np.ndarray, held: bool = False, G: np.ndarray | None = None,
                  which: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nominal ν̂ (H, 6) and responses G (H, 6, nu) (:meth:`OnlineIdentifier.responses` from the
        observed measurement). With ``G`` and ``which`` given, only the columns ``which`` are
        recomputed, the others kept (in place)."""
        nu, G = self.online.responses(tau, h, held, self._y0, self._a0, G, which)
        return (nu if self.offset is None else self.offset.correct(nu)), G

    def learn(self, tau: np.ndarray, adapt: bool = True) -> None:
        """Feed the applied command (identifier order) and the observed measurement to the
        identifier; it adapts if ``self.adapt`` and ``adapt`` (the adaptation guard's verdict)."""
        if self.backbone is not None and self.adapt:
            self.backbone.before_step(self.online, tau, self._ym, self._a0 if self.aux else None, adapt)
        # the controllers read their sensitivities from the rollouts, not from this step
        self.online.step(tau, self._ym, a_meas=self._a0 if self.aux else None, adapt=self.adapt and adapt,
                         sensitivity=False)


# ----------------------------------------------------------------------------------- kinematics


def loop_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """C (3, 6): loop rates w = C ν — surge u, θ̇ = cos φ q − sin φ r, ψ̇ = (sin φ q + cos φ r)/cos θ."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct = math.cos(theta)
    ct = ct if abs(ct) > 1e-3 else math.copysign(1e-3, ct)
    C = np.zeros((3, 6))
    C[0, 0] = 1.0
    C[1, 4], C[1, 5] = cf, -sf
    C[2, 4], C[2, 5] = sf / ct, cf / ct
    return C


def reference_horizon(ref: Reference, psi0: float, H: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Loop references at k+1..k+H: z_ref (H, 3) = (0 along-track lead, θ_d, ψ_d unwrapped near ψ0)
    and rate references w_ref (H, 3) = (speed_d, θ̇_d, ψ̇_d). From ``ref.preview`` when present
    (its increments added to the reference now, resampled at ``dt``, last sample held), else the reference extrapolated at its current
    rates ``q_d``, ``r_d`` (a constant reference when they are 0, as without a reference filter)."""
    zr = np.empty((H, 3))
    wr = np.zeros((H, 3))
    zr[:, 0] = 0.0
    pv = ref.preview
    psi_now = psi0 + wrap_pi(float(ref.psi_d) - psi0)  # the reference now, unwrapped next to ψ0
    if pv is None:  # first-order hold: the reference's value and rate (constant when the rates are 0)
        tq = dt * np.arange(1, H + 1)
        q_d, r_d = float(ref.q_d), float(ref.r_d)
        zr[:, 1] = ref.theta_d + q_d * tq
        zr[:, 2] = psi_now + r_d * tq
        wr[:, 0] = ref.speed_d
        wr[:, 1] = q_d
        wr[:, 2] = r_d
        return zr, wr
    pth = np.asarray(pv.theta_d, dtype=np.float64)
    has_speed = pv.speed_d is not None
    preview_horizon(float(ref.theta_d), psi_now, float(ref.speed_d), float(pv.dt), pth, np.asarray(pv.psi_d, dtype=np.float64),
                    np.asarray(pv.speed_d, dtype=np.float64) if has_speed else pth, has_speed, float(dt), zr, wr)
    return zr, wr


def measured_loops(m: Measurement, ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z0 (3,) = (−along-track error, θ, ψ), w0 (3,) = loop rates now, and C = loop_rate_matrix(φ, θ)."""
    y = np.asarray(m.y, dtype=float)
    theta = float(y[_I_THETA])
    ae = float(ref.along_track_error)
    z0 = np.array([-(ae if math.isfinite(ae) else 0.0), theta, float(y[_I_PSI])])
    C = loop_rate_matrix(float(y[_I_PHI]), theta)
    return z0, C @ y[_I_NU], C


def integrate_loops(z0: np.ndarray, w0: np.ndarray, W: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    """z(k+1..k+H) (H, 3) from loop rates W (H, 3) at k+1..k+H (trapezoid); the along-track lead
    grows with u − speed_d."""
    Wa = np.vstack([w0[None, :], W])
    inc = 0.5 * dt * (Wa[:-1] + Wa[1:])
    inc[:, 0] -= dt * speed
    return z0[None, :] + np.cumsum(inc, axis=0)


# ----------------------------------------------------------------------------------- 2-DOF


#: the model-based controllers' bound on one on-line learning step of their model (a fraction of the
#: one-step error; OnlineIdentifier.step_limit) [choice]: the model must adapt on a time scale of
#: several prediction horizons (1 / 0.02 = 50 samples, 2.5 MPC horizons). With the paper's bound (1)
#: the backbone model's 36-regressor residual removes about a third of each one-step error per
#: sample; that fast re-fit of the one-step error ruins its multi-step predictions (docs/control.md).
MODEL_STEP_LIMIT = 0.02

_SCALE_W = np.array([0.1, math.radians(1.0), math.radians(1.0)])  # loop-rate scales (m/s, rad/s)


class ModelBasedSettings(BaseModel):
    """The settings both model-based controllers share (``hnfn_2dof``: :class:`TwoDOFSettings`,
    ``hnfn_mpc``: :class:`~hnfn_auv.control.mpc.MPCSettings`): the model, its domain, its on-line
    learning, the state and current estimates and the backbone adaptation."""

    model_config = ConfigDict(extra="forbid")

    adapt_model: bool = Field(True, description="adapt the HNFN model on line (the identifier's own guarded BP)")
    step_fraction: float = Field(0.02, gt=0, le=0.5, description="finite-difference step of the rollout responses, of each input's range")
    refresh_all: bool = Field(False, description="recompute the response to every input each sample (default: one input per sample, in turn)")
    refresh_period: int = Field(2, ge=1, le=30, description="samples between two refreshes of one input's response (with refresh_all false)")
    stay_in_model_domain: bool = Field(True, description="keep commands inside the input range the model was trained on")
    domain_margin: float = Field(0.0, ge=0, le=1, description="the model's input range widened by this fraction of the input's "
                                 "actuator range, away from the range's middle only (with stay_in_model_domain)")
    restart_gain: float = Field(1.0, gt=0, le=1, description="1: restart from the measurement; < 1: the model's prediction "
                                "corrected by this fraction of the innovation (against sensor noise)")
    model_step_limit: float = Field(MODEL_STEP_LIMIT, gt=0, le=2, description="largest fraction of its one-step error one on-line "
                                    "learning step of the model may remove (OnlineIdentifier.step_limit; the paper's guard: 1)")
    estimator: EstimatorSettings = Field(default_factory=EstimatorSettings,
                                         description="state estimate and adaptation guard (control/estimation.py)")
    current: CurrentSettings = Field(default_factory=CurrentSettings,
                                     description="water-current estimate: the model fed water-relative velocities (control/estimation.py)")
    domain_fallback: bool = Field(True, description="outside the velocities the model was trained on, plan with the measured "
                                  "velocities held instead of the model's free response (ControllerEstimation.prediction)")
    backbone: BackboneAdaptationSettings = Field(default_factory=BackboneAdaptationSettings,
                                                 description="RLS adaptation of the model's backbone (control/backbone.py)")
    supervisor: SupervisorSettings = Field(default_factory=SupervisorSettings,
                                           description="hand over to a feedback fallback outside the model's trusted domain "
                                           "(control/supervisor.py)")


class TwoDOFSettings(ModelBasedSettings):
    """Settings of ``hnfn_2dof`` (also the fields of its controller file)."""

    coincidence: tuple[int, int, int] = Field((8, 3, 3), description="surge, pitch, yaw: samples ahead (1..50) at which the predicted rate must meet its target (input held)")
    kp: tuple[float, float, float] = Field((0.2, 1.5, 1.5), description="surge, pitch, yaw: loop-error feedback (1/s)")
    ki: tuple[float, float, float] = Field((0.01, 0.02, 0.02), description="surge, pitch, yaw: integral feedback (1/s^2)")
    regularisation: float = Field(1e-3, gt=0, description="λ of the Newton step (normalised by the input ranges)")
    newton_fraction: float = Field(0.5, gt=0, le=1, description="fraction of the Newton step taken per sample (1: deadbeat)")

    #: names of the tunable vector (log10 of these values)
    TUNABLE: ClassVar[tuple[str, ...]] = ("kp.surge", "kp.pitch", "kp.yaw", "ki.surge", "ki.pitch", "ki.yaw", "regularisation",
                                          "newton_fraction", "restart_gain")

    @field_validator("coincidence")
    @classmethod
    def _coincidence(cls, v):
        if not all(1 <= int(x) <= 50 for x in v):
            raise ValueError(f"expected 1..50 samples per loop, got {v}")
        return v

    def tunable_vector(self) -> np.ndarray:
        return np.log10(np.array([*self.kp, *self.ki, self.regularisation, self.newton_fraction, self.restart_gain]))

    def with_vector(self, v: Sequence[float]) -> "TwoDOFSettings":
        x = 10.0 ** np.asarray(v, dtype=float)
        if x.shape != (9,):
            raise ValueError(f"hnfn_2dof: expected 9 tunable values {self.TUNABLE}, got {x.shape}")
        return self.model_copy(update={"kp": tuple(map(float, x[:3])), "ki": tuple(map(float, x[3:6])), "regularisation": float(x[6]),
                                       "newton_fraction": float(min(x[7], 1.0)), "restart_gain": float(min(x[8], 1.0))})


#: log10 search box of the tunable vector (same order as TwoDOFSettings.TUNABLE)
TWO_DOF_BOUNDS = np.log10(np.array([[0.01, 5.0], [0.02, 10.0], [0.02, 10.0], [1e-4, 1.0], [1e-4, 2.0], [1e-4, 2.0], [1e-6, 1.0],
                                     [0.05, 1.0], [0.1, 1.0]]))


class _ModelBased:
    """What both model-based controllers share: the predictor, limits in the identifier's order."""

    def __init__(self, identifier, context: ControllerContext, adapt: bool, where: str):
        self.context = context
        self.output_names = tuple(context.output_names)
        if len(self.output_names) != 3:
            raise ControllerFileError(f"{where}: the model-based controllers drive 3 inputs (surge, pitch, yaw); got {self.output_names}")
        self.predictor = HNFNPredictor(identifier, self.output_names, adapt, where, self.settings.restart_gain,
                                       self.settings.model_step_limit, self.settings.backbone)
        p = self.predictor.perm
        self.umin = np.asarray(context.output_min, dtype=float)[p]
        self.umax = np.asarray(context.output_max, dtype=float)[p]
        self.urange = self.umax - self.umin
        if not np.all(self.urange > 0):
            raise ControllerFileError(f"{where}: every input needs output_min < output_max, got {context.output_min}, {context.output_max}")
        self.dt = float(context.control_period)
        # commands stay inside the inputs the model was trained on (where it is not flat), when
        # that range overlaps the actuator limits [choice: a trust region for the model]
        dlo, dhi = self.predictor.input_domain()
        self.cmin, self.cmax = self.umin.copy(), self.umax.copy()
        if self.settings.stay_in_model_domain:
            # the margin widens an end only away from the middle of the actuator range (larger
            # commands, which a weaker or heavier plant needs), never towards it (smaller ones, e.g.
            # reverse thrust, than the model was trained on) [choice, docs/control.md]
            pad = self.settings.domain_margin * self.urange
            amid = 0.5 * (self.umin + self.umax)
            lo = np.maximum(self.umin, np.where(dlo < amid, dlo - pad, dlo))
            hi = np.minimum(self.umax, np.where(dhi > amid, dhi + pad, dhi))
            ok = lo < hi
            self.cmin[ok], self.cmax[ok] = lo[ok], hi[ok]
        #: first command / plan: the middle of the model's input range (its training data), within the limits
        mid = np.where(np.isfinite(dlo) & np.isfinite(dhi), 0.5 * (dlo + dhi), 0.5 * (self.umin + self.umax))
        self.u_start = np.clip(mid, self.cmin, self.cmax)
        self.estimation = ControllerEstimation(self.settings.estimator, self.dt, self.urange, self.settings.current,
                                               self.predictor.state_domain(), self.settings.domain_fallback)
        #: a supervisor's hook (control/supervisor.py): outputs-order command -> the command applied instead,
        #: which the controller then learns with and starts its next step from; None: its own command
        self.command_filter = None
        #: the controller's own command of the last step (identifier order), before ``command_filter``
        self.proposed = self.u_start.copy()

    def __setstate__(self, d):  # unpickled: as after reset() (the model as loaded)
        self.__dict__.update(d)
        self.reset()

    def _which(self) -> np.ndarray:
        """Inputs whose response is recomputed this sample: all on the first sample (or with
        ``refresh_all``), else one every ``refresh_period`` samples, in turn; the others keep
        their last value."""
        k = self._k
        self._k += 1
        if k == 0 or self.settings.refresh_all:
            return np.ones(3, dtype=np.bool_)
        w = np.zeros(3, dtype=np.bool_)
        period = self.settings.refresh_period
        if k % period == 0:
            w[(k // period) % 3] = True
        return w

    def _trusted(self, G: np.ndarray, C: np.ndarray) -> np.ndarray:
        """The model is flat outside the states and inputs it was trained on (its regressors and
        predictions are clipped) and may even reverse its sensitivity there: a vehicle that got
        there (a turn faster than any in the training data) would see no effect, or the opposite
        effect, of its commands and stay there. Per input, the summed response of the loop rates
        (C G) on the loop the input drives most is its control effectiveness; where that changes
        sign or falls below 1 % of the largest seen, the input's response is replaced by the
        trusted one of largest effectiveness (a small step rather than none; counted in
        ``untrusted``)."""
        if self._G_good is None:
            self._G_good = G.copy()
            self._G_best = G.copy()
            self._eff = np.einsum("lo,hoi->li", C, G)
            self._lead = np.argmax(np.abs(self._eff), axis=0).astype(np.int64)
        self.untrusted += _trust_update(G, C, self._G_good, self._eff, self._lead, self._G_norm, self._G_best)
        return self._G_good

    def _reset_trust(self) -> None:
        self.estimation.reset(self.predictor)  # after the predictor's reset: the guard binds to its parameters
        self._zf = self._wf = None  # observer state of restart_gain < 1
        self._G_good = None
        self._G_norm = np.zeros(3)
        self.untrusted = 0

    def stats(self) -> dict[str, Any]:
        """Counts of the trust check, the state and current estimates and the backbone adaptation."""
        return {"untrusted_responses": self.untrusted, **self.estimation.stats(), **self.predictor.backbone_stats()}

    def _observe(self, measurement: Measurement) -> Measurement:
        """The state estimate of ``measurement`` (the measurement itself if disabled), which the
        model observes through the water (the current estimate); returns the estimate."""
        measurement = self.estimation.measurement(measurement, self.predictor)
        self.predictor.observe(self.estimation.water_relative(measurement, self.predictor))
        return measurement

    def _loops_now(self, measurement: Measurement, reference: Reference):
        """z0, w0, C from the measurement; with ``restart_gain`` < 1 the pitch and heading and the
        loop rates are the model's prediction corrected by that fraction of the innovation."""
        z0, w0, C = measured_loops(measurement, reference)
        L = self.settings.restart_gain
        if L < 1.0:
            if self._zf is not None and self.predictor.online.has_state:
                w_pred = C @ self.estimation.over_ground(self.predictor.online.prediction)
                w0 = w_pred + L * (w0 - w_pred)
                for l in (1, 2):
                    zp = self._zf[l] + 0.5 * self.dt * (self._wf[l] + w0[l])
                    z0[l] = zp + L * wrap_pi(z0[l] - zp)
            self._zf, self._wf = z0.copy(), w0.copy()
        return z0, w0, C

    def _fd_step(self, tau0: np.ndarray) -> np.ndarray:
        """Finite-difference steps pointing into the allowed range from ``tau0`` (at the upper
        end of the model's range a forward step would see the clipped, flat model)."""
        return np.where(tau0 + self._h > self.cmax, -self._h, self._h)

    def _to_outputs(self, tau: np.ndarray) -> np.ndarray:
        out = np.empty(3)
        out[self.predictor.perm] = tau
        return out

    def proposed_outputs(self) -> np.ndarray:
        """The controller's own command of the last step (outputs order), before ``command_filter``."""
        return self._to_outputs(self.proposed)

    def _apply_filter(self, tau: np.ndarray) -> np.ndarray:
        """``tau`` (identifier order) kept as :attr:`proposed`; the command applied instead when a
        supervisor's ``command_filter`` is set (identifier order), else ``tau``."""
        self.proposed = tau.copy()
        f = self.command_filter
        if f is None:
            return tau
        return np.asarray(f(self._to_outputs(tau)), dtype=float)[self.predictor.perm]


class HNFN2DOF(_ModelBased):
    """Inverse-model feed-forward (Newton step on the HNFN prediction) plus feedback; see the module doc."""

    def __init__(self, identifier, context: ControllerContext, settings: TwoDOFSettings | None = None, name: str = "hnfn_2dof",
                 where: str = "hnfn_2dof"):
        self.settings = settings or TwoDOFSettings()
        super().__init__(identifier, context, self.settings.adapt_model, where)
        self.name = name
        s = self.settings
        self._kp = np.array(s.kp, dtype=float)
        self._ki = np.array(s.ki, dtype=float)
        self._h = s.step_fraction * self.urange
        self._regv = s.regularisation / self.urange**2
        self._wt = 1.0 / _SCALE_W**2
        self._m = np.array(s.coincidence, dtype=np.int64)
        self._rows = self._m - 1
        self._held = np.empty((int(self._m.max()), 3))
        self._vec = np.empty((4, 3))
        self._par = np.vstack([self._wt, self._regv, self._kp, self._ki, self.cmin, self.cmax, np.full(3, s.newton_fraction)])
        self.reset()

    def reset(self) -> None:
        self.predictor.reset()
        self._tau = self.u_start.copy()
        self._integral = np.zeros(3)
        self._k = 0
        self._G = np.zeros((int(self._m.max()), 6, 3))
        self._reset_trust()
        self.last: dict[str, Any] = {}

    @property
    def preview_steps(self) -> int:
        """Samples of ``Reference.preview`` this controller uses (the runner passes that many)."""
        return int(self._m.max())

    def feedforward(self) -> np.ndarray:
        """The last command's feed-forward part (τ(k−1) plus the step to the reference's rates), output order."""
        o = self.last["out"]
        return self._to_outputs(o[0] - o[2]) if self.last else np.full(3, np.nan)

    def feedback(self) -> np.ndarray:
        """The last command's feedback part (the kp, ki terms of the Newton step), output order."""
        return self._to_outputs(self.last["out"][2]) if self.last else np.full(3, np.nan)

    # tuning interface -------------------------------------------------------------------
    def tunable_parameters(self) -> np.ndarray:
        """log10 of the tunable gains (names ``TwoDOFSettings.TUNABLE``, box ``TWO_DOF_BOUNDS``)."""
        return self.settings.tunable_vector()

    def with_parameters(self, v: Sequence[float]) -> "HNFN2DOF":
        """A fresh controller (model as loaded) with the tunable vector ``v``."""
        return HNFN2DOF(self.predictor.template, self.context, self.settings.with_vector(v), self.name)

    def step(self, measurement: Measurement, reference: Reference, dt: float) -> np.ndarray:
        pr = self.predictor
        measurement = self._observe(measurement)
        mc = self._m
        m = int(mc.max())
        z0, w0, C = self._loops_now(measurement, reference)
        zr, wr = reference_horizon(reference, z0[2], m, self.dt)
        tau0 = self._tau
        d = self.estimation.disturbance()
        self._held[:] = tau0 + d if d.size else tau0  # the model is fed command + disturbance estimate
        nu_hat, G = pr.responses(self._held, self._fd_step(tau0), held=True, G=self._G, which=self._which())
        nu_hat = self.estimation.prediction(nu_hat, measurement)  # over ground; measured, held, outside the model's domain
        G = self._trusted(G, C)
        vec = self._vec
        vec[0], vec[1], vec[3] = z0, w0, tau0
        vec[2] = (-z0[0], wrap_pi(float(reference.theta_d) - z0[1]), wrap_pi(float(reference.psi_d) - z0[2]))
        out, J = np.empty((6, 3)), np.empty((3, 3))
        held = self._integral.copy() if self.command_filter is not None else None  # not flying: its integral held
        _two_dof_core(nu_hat, G, C, zr, wr, self._rows, self.dt, self._par, vec, self._integral, out, J)
        tau = self._apply_filter(out[0])
        if held is not None:
            self._integral[:] = held
        self._tau = tau
        self.estimation.learn(pr, tau, self.cmin, self.cmax)
        self.last = {"out": out, "J": J}  # identifier input order; see feedforward()/feedback()
        return self._to_outputs(tau)


def build_hnfn_2dof(identifier, context: ControllerContext, settings: TwoDOFSettings | Mapping[str, Any] | None = None,
                    name: str = "hnfn_2dof") -> HNFN2DOF:
    """The 2-DOF controller over an identified HNFN model (file path, CoupledIdentifier or OnlineIdentifier)."""
    return _build(HNFN2DOF, TwoDOFSettings, identifier, context, settings, name)


def _build(ctl_cls, settings_cls, identifier, context, settings, name):
    if isinstance(settings, Mapping):
        settings = settings_cls.model_validate(dict(settings))
    return ctl_cls(identifier, context, settings, name)


def _file_model(settings_cls, kind: str):
    """The controller-file schema of ``kind``: its settings plus type, identifier, name, description."""
    from pydantic import create_model

    return create_model(f"{settings_cls.__name__}File", __base__=settings_cls,
                        type=(str, Field(pattern=f"^{kind}$")),
                        identifier=(str, Field(description="identified HNFN model (JSON), relative to this file")),
                        name=(str, kind), description=(str, ""))


def _resolve(source: str, rel: str) -> Path:
    base = Path(source).parent if source and not source.startswith("<") else Path(".")
    p = Path(rel)
    return p if p.is_absolute() else base / p


def _from_config(ctl_cls, settings_cls, file_cls, cfg: Mapping[str, Any], context: ControllerContext, source: str):
    try:
        c = file_cls.model_validate(dict(cfg))
    except ValidationError as exc:
        raise ControllerFileError(format_validation_error(exc, source)) from None
    path = _resolve(source, c.identifier)
    if not path.exists():
        raise ControllerFileError(f"{source}: field 'identifier': no such model file {path} (make one with `hnfn-auv identify-paper --out DIR` "
                                  "-> DIR/model_extended.json, or `hnfn-auv reproduce` -> DIR/stages/identifier_extended.json)")
    settings = settings_cls.model_validate(c.model_dump(exclude={"type", "identifier", "name", "description"}))
    from hnfn_auv.control.supervisor import supervise

    return supervise(ctl_cls(str(path), context, settings, c.name, where=f"{source}: field 'identifier'"), context, source=source)


TwoDOFFile = _file_model(TwoDOFSettings, "hnfn_2dof")


def hnfn_2dof_from_config(cfg: Mapping[str, Any], context: ControllerContext, source: str = "<config>") -> HNFN2DOF:
    return _from_config(HNFN2DOF, TwoDOFSettings, TwoDOFFile, cfg, context, source)


def write_controller_file(path, kind: str, identifier: str, settings: BaseModel | None = None, name: str | None = None,
                          description: str = "") -> Path:
    """Write a controller file of ``type = kind`` (``hnfn_2dof`` or ``hnfn_mpc``) whose model is
    ``identifier`` (a path relative to the file, e.g. ``identifier_extended.json`` next to it),
    with ``settings`` (default: the controller's defaults). Atomic write."""
    from hnfn_auv.control.tuning import _toml_value
    from hnfn_auv.io import atomic_write_text

    if kind == "hnfn_2dof":
        settings = settings or TwoDOFSettings()
    elif kind == "hnfn_mpc":
        from hnfn_auv.control.mpc import MPCSettings

        settings = settings or MPCSettings()
    else:
        raise ValueError(f"write_controller_file: kind must be 'hnfn_2dof' or 'hnfn_mpc', got {kind!r}")
    lines = [f"type = {_toml_value(kind)}", f"name = {_toml_value(name or kind)}", f"description = {_toml_value(description)}",
             f"identifier = {_toml_value(str(identifier))}"]
    d = settings.model_dump()
    lines += [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]", *(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())]
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


register_controller_type("hnfn_2dof", hnfn_2dof_from_config)
