"""On-line adaptation of the identified model's linear backbone (``hnfn_2dof``, ``hnfn_mpc``).

The identified model's linear ARX backbone carries the vehicle's dynamics; the on-line learning of
the identifier (its guarded BP) adapts only the residual HNFN. When the plant changes (weaker
pumps, a thrust loss, other damping or added mass, a trim moment) the model the controllers predict
with stays the nominal one. :class:`BackboneRLS` adapts a few physically meaningful corrections
of the backbone by recursive least squares with exponential forgetting, per adapted sub-model j
(output y, the backbone predicting its increment Δy(k+1) from the regressors at k):

- **input effectiveness** g_i (one per input i the sub-model reads): every backbone coefficient
  of input i (all its lags) is the identified one × (1 + g_i), i.e. the model's transfer from
  input i to y scaled by 1 + g_i (what a pump's or a thruster's effectiveness change does);
- **own dynamics** a: added to the coefficient of y(k) itself (a change of the damping of y,
  Δa ≈ −Δt Δd / m');
- **bias** c: added to the intercept, in units of y's training spread per sample (a trim moment:
  a centre-of-gravity shift).

**What is learnt** [choice, measured, docs/control.md]: the error of the model's m-sample
prediction (``window``, default 10 samples = 1 s), not of its one-step prediction. Every
``stride`` samples at which the adapted outputs are measured, the identifier's run state is saved
(``OnlineIdentifier.snapshot``); m samples later the rollout from that state under the commands
actually applied (``rollout_from``, the model's current parameters) gives ŷ(k+m), the error is
e = y(k+m) − ŷ(k+m) and the regressor ψ = ∂ŷ(k+m)/∂θ is the rollout's one-sided difference in each
free parameter (a Gauss-Newton / recursive prediction-error step; for m = 1 ψ is exactly
(s_y, Σ_l b⁰_{i,l} u_i(k−l), y(k)), b⁰ the identified input coefficients, s_y y's training
spread, which the tests check against the identifier's analytic parameter Jacobian). On our plant
the one-step error is dominated by sensor noise amplified by the ARX(4) lag coefficients, and in
closed loop the commands are correlated with it: one-step RLS drove the effectiveness factors to
their bounds on the nominal plant; over 1 s the input's effect stands out of the noise. Then the
standard RLS step

    K = P ψ / (λ r + ψᵀ P ψ),  θ ← Π(θ + K e),  P ← (P − K ψᵀ P) / λ,

λ = exp(−Δt_update / ``forgetting_time_s``), r = σ_e² (σ_e = ``error_std`` · s_y, the m-sample
error the identified model leaves on the nominal plant, about 0.1 s_y for q and r),
with the guards:

- **bounded parameters** (projection Π onto the box): 1 + g ∈ ``gain_range``, |a| ≤
  ``dynamics_bound``, |c| ≤ ``bias_bound``;
- **dead zone**: no update while |e| ≤ ``dead_zone`` · σ_e (an error the nominal model leaves anyway);
- **covariance bound**: P is scaled back whenever its trace exceeds that of the prior P₀ (the
  forgetting cannot wind the covariance up while the data carry no information — a standard
  covariance resetting/limiting guard), and a non-positive or non-finite P is reset to P₀;
- **freeze**: a window that contains a sample the controller's adaptation guard refuses (a command
  at its limit with the estimator's ``freeze_on_saturation``) is dropped.

The corrections are written into the running identifier's coefficients (in place), so the
rollouts, responses and the analytic sensitivity of both controllers use the adapted model; the
model as loaded is kept as the template (``reset`` starts from it).

:class:`IncrementOffset` (``offset_outputs``, on by default for u, independent of ``enabled``) is
the offset-free part: a per-sample offset of chosen outputs, estimated from the identifier's own
prediction errors and added to the controllers' predictions as a ramp, outside the model (see its
doc; docs/control.md, "Model-based control when the plant changes").
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hnfn_auv.ident.kernels import KIND_INPUT, RF_LIN, RF_SCALE, RI_IDX, RI_KIND, RI_LAG, SF_LIN0

__all__ = ["BackboneAdaptationSettings", "BackboneRLS", "IncrementOffset", "rls_update"]

_OUTPUTS = ("u", "v", "w", "p", "q", "r")


class BackboneAdaptationSettings(BaseModel):
    """The ``[backbone]`` table of a model-based controller file (see the module doc)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(False, description="adapt the backbone's input effectiveness, own dynamics and bias by RLS")
    gain_outputs: tuple[str, ...] = Field(("q", "r"), description="sub-models whose input effectiveness is adapted")
    bias_outputs: tuple[str, ...] = Field((), description="sub-models whose intercept (a trim force or moment) is adapted")
    dynamics_outputs: tuple[str, ...] = Field((), description="sub-models whose own coefficient of y(k) is adapted")
    gains: Literal["principal", "all"] = Field("principal", description="which inputs' effectiveness a sub-model adapts: the one "
                                               "that drives it most (its largest lag-0 coefficient × input spread) or all it reads")
    forgetting_time_s: float = Field(20.0, gt=0, description="RLS memory: λ = exp(-Δt / forgetting_time_s) per update")
    gain_std: float = Field(0.5, gt=0, description="prior std of each effectiveness correction g (P₀)")
    dynamics_std: float = Field(0.05, gt=0, description="prior std of the own-dynamics correction a (P₀)")
    bias_std: float = Field(0.1, gt=0, description="prior std of the bias c, in units of y's training spread per sample (P₀)")
    gain_range: tuple[float, float] = Field((0.2, 3.0), description="bounds of the effectiveness factor 1 + g")
    dynamics_bound: float = Field(0.2, gt=0, description="bound of |a| (per sample)")
    bias_bound: float = Field(1.0, gt=0, description="bound of |c| (y's training spread per sample)")
    error_std: float = Field(0.1, gt=0, description="std of the window's prediction error the nominal model leaves, of y's training spread (RLS r)")
    window: int = Field(10, ge=1, le=50, description="samples m of the prediction whose error is learnt (ŷ(k+m) from y(k))")
    stride: int = Field(5, ge=1, le=50, description="samples between the starts of two windows")
    dead_zone: float = Field(1.0, ge=0, description="no update while |e| ≤ dead_zone × error_std × y's training spread")
    offset_outputs: tuple[str, ...] = Field(("u",), description="sub-models whose increment offset (a constant acceleration the "
                                            "model misses) is estimated from the prediction errors (IncrementOffset; on "
                                            "whenever non-empty, independent of `enabled`)")
    offset_time_s: float = Field(10.0, gt=0, description="time constant of the offset estimate (s)")
    offset_bound: float = Field(0.05, gt=0, description="bound of |offset| (y's training spread per sample)")

    @field_validator("gain_outputs", "bias_outputs", "dynamics_outputs", "offset_outputs")
    @classmethod
    def _outputs(cls, v):
        bad = [o for o in v if o not in _OUTPUTS]
        if bad or len(set(v)) != len(v):
            raise ValueError(f"expected distinct body velocities from {_OUTPUTS}, got {list(v)}")
        return tuple(v)

    @property
    def outputs(self) -> tuple[str, ...]:
        """Every adapted sub-model."""
        return tuple(o for o in _OUTPUTS if o in self.gain_outputs + self.bias_outputs + self.dynamics_outputs)

    @model_validator(mode="after")
    def _one_intercept(self):
        both = sorted(set(self.offset_outputs) & set(self.bias_outputs)) if self.enabled else []
        if both:
            raise ValueError(f"offset_outputs and bias_outputs both adapt the intercept of {both}: choose one")
        return self

    @field_validator("gain_range")
    @classmethod
    def _gain_range(cls, v):
        if not 0.0 < v[0] < 1.0 < v[1]:
            raise ValueError(f"expected 0 < low < 1 < high, got {list(v)}")
        return v


@njit(cache=True)
def rls_update(theta, P, P0, lo, hi, psi, e, lam, r, dead):
    """One guarded RLS step of one sub-model (in place): θ (n,), P (n, n), prior P₀, box [lo, hi],
    regressor ψ (n,), prediction error e, forgetting factor λ, error variance r, dead-zone half
    width. Returns 1 if it updated, 0 if the dead zone held it."""
    n = theta.shape[0]
    if not (abs(e) > dead):
        return 0
    Pp = P @ psi
    s = lam * r + psi @ Pp
    if not (s > 0.0) or not np.isfinite(s):
        P[:, :] = P0
        return 0
    for i in range(n):
        theta[i] += Pp[i] * e / s
        if theta[i] < lo[i]:
            theta[i] = lo[i]
        elif theta[i] > hi[i]:
            theta[i] = hi[i]
    for i in range(n):
        for j in range(n):
            P[i, j] = (P[i, j] - Pp[i] * Pp[j] / s) / lam
    tr, tr0 = 0.0, 0.0
    ok = True
    for i in range(n):
        tr += P[i, i]
        tr0 += P0[i, i]
        if not (P[i, i] >= 0.0) or not np.isfinite(P[i, i]):
            ok = False
    if not ok:
        P[:, :] = P0
    elif tr > tr0:
        P *= tr0 / tr
    return 1


class BackboneRLS:
    """RLS on the backbone corrections of the adapted sub-models of an ``OnlineIdentifier``.

    ``bind(online)`` after each new identifier (reset); ``before_step(online, tau, y, a, allowed)``
    just before the identifier's step at k (opens a window at k every ``stride`` samples where every
    adapted output is measured, extends the open ones by the command τ(k)); ``update(online, y)``
    with the measurement of the next sample, before the controller predicts (closes the windows of
    ``window`` samples: learns from their error and writes the corrected coefficients into the
    identifier). Parameter order per sub-model: (c, g for each identifier input, a).
    """

    def __init__(self, settings: BackboneAdaptationSettings, model, dt: float):
        self.settings = s = settings
        self.dt = float(dt)
        self.inputs = tuple(model.input_names)
        nu = len(self.inputs)
        self.n_par = 2 + nu
        outs = tuple(model.output_names)
        self.output_names = outs
        self.subs: list[dict[str, Any]] = []
        for j, sm in enumerate(model.submodels):
            if sm.output not in s.outputs:
                continue
            ro, N = int(model._SI[j, 4]), int(model._SI[j, 1])
            RI = model._RI[ro:ro + N]
            o = outs.index(sm.output)
            rows_in = [np.array([ro + q for q in range(N) if RI[q, RI_KIND] == KIND_INPUT and RI[q, RI_IDX] == i], dtype=np.int64) for i in range(nu)]
            own = model._own_row(j)
            # y's training spread: the normalisation scale of its own fed-back regressor
            s_y = float(abs(model._RF[own, RF_SCALE])) if own >= 0 else 1.0
            # the input that drives it most: largest |lag-0 coefficient| × the input's spread
            drive = [max((abs(model._RF[r, RF_LIN] * model._RF[r, RF_SCALE]) for r in rows if model._RI[r, RI_LAG] == 0), default=0.0)
                     for rows in rows_in]
            self.subs.append({"j": j, "o": o, "rows_in": rows_in, "own": own, "s_y": s_y,
                              "principal": int(np.argmax(drive))})
        self.n_sub = len(self.subs)
        self._outs = np.array([sub["o"] for sub in self.subs], dtype=np.int64)
        n = self.n_par
        sd = np.concatenate([[s.bias_std], np.full(nu, s.gain_std), [s.dynamics_std]])
        self._P0 = np.zeros((self.n_sub, n, n))
        self._lo = np.zeros((self.n_sub, n))
        self._hi = np.zeros((self.n_sub, n))
        self._free: list[np.ndarray] = []
        for a, sub in enumerate(self.subs):
            reads = np.array([1.0] + [float(r.size > 0) for r in sub["rows_in"]] + [float(sub["own"] >= 0)])
            if s.gains == "principal":
                reads[1:1 + nu] = 0.0
                reads[1 + sub["principal"]] = 1.0
            name = outs[sub["o"]]
            mask = np.concatenate([[name in s.bias_outputs], np.full(nu, name in s.gain_outputs),
                                   [name in s.dynamics_outputs]]).astype(float)
            m = mask * reads
            self._P0[a] = np.diag((sd * m) ** 2)
            lo = np.concatenate([[-s.bias_bound], np.full(nu, s.gain_range[0] - 1.0), [-s.dynamics_bound]])
            hi = np.concatenate([[s.bias_bound], np.full(nu, s.gain_range[1] - 1.0), [s.dynamics_bound]])
            self._lo[a], self._hi[a] = lo * m, hi * m
            self._free.append(np.flatnonzero(m > 0))
        self._sig = np.array([s.error_std * sub["s_y"] for sub in self.subs])
        self._dead = s.dead_zone * self._sig
        self.online = None
        self.reset_parameters()

    # ------------------------------------------------------------------ state
    def reset_parameters(self) -> None:
        n = self.n_par
        self.theta = np.zeros((self.n_sub, n))
        self.P = self._P0.copy()
        self._windows: list[dict[str, Any]] = []
        self._k = 0
        self._since = 0.0
        self.updates = 0
        self.dead = 0
        self._e2 = np.zeros(self.n_sub)
        self._ne = np.zeros(self.n_sub)

    def bind(self, online) -> None:
        """Start on a new (freshly loaded) identifier: the corrections start at zero."""
        self.online = online
        m = online.model
        self._c0 = np.array([m._SF[sub["j"], SF_LIN0] for sub in self.subs])
        self._b0 = [[m._RF[r, RF_LIN].copy() for r in sub["rows_in"]] for sub in self.subs]
        self._a0 = np.array([m._RF[sub["own"], RF_LIN] if sub["own"] >= 0 else 0.0 for sub in self.subs])
        self.reset_parameters()

    def factors(self) -> dict[str, dict[str, float]]:
        """The current corrections per adapted output: ``bias`` (per sample, y's units), the
        effectiveness factor 1 + g per input, ``own`` (added to y(k)'s coefficient)."""
        out = {}
        for a, sub in enumerate(self.subs):
            th = self.theta[a]
            d = {"bias": float(th[0] * sub["s_y"])}
            d.update({f"gain:{n}": float(1.0 + th[1 + i]) for i, n in enumerate(self.inputs)})
            d["own"] = float(th[-1])
            out[self.output_names[sub["o"]]] = d
        return out

    def stats(self) -> dict[str, Any]:
        rms = np.sqrt(self._e2 / np.maximum(self._ne, 1)) / np.array([sub["s_y"] for sub in self.subs])
        return {"backbone_updates": int(self.updates), "backbone_dead_zone": int(self.dead),
                "backbone_error_rms": {self.output_names[sub["o"]]: float(v) for sub, v in zip(self.subs, rms)}}

    # ------------------------------------------------------------------ the model
    def _write(self, a: int, th: np.ndarray | None = None) -> None:
        """Sub-model a's backbone coefficients = the identified ones corrected by θ (in place)."""
        m, sub = self.online.model, self.subs[a]
        th = self.theta[a] if th is None else th
        m._SF[sub["j"], SF_LIN0] = self._c0[a] + th[0] * sub["s_y"]
        for i, rows in enumerate(sub["rows_in"]):
            if rows.size:
                m._RF[rows, RF_LIN] = self._b0[a][i] * (1.0 + th[1 + i])
        if sub["own"] >= 0:
            m._RF[sub["own"], RF_LIN] = self._a0[a] + th[-1]

    def window_regressors(self, online, state, U, y0, a0) -> tuple[np.ndarray, np.ndarray]:
        """ŷ(k+m) of every output over a window (the rollout from ``state`` under ``U``, (m, nu))
        and ψ (n_sub, n_par) = ∂ŷ_o(k+m)/∂θ of each adapted sub-model's own output, by one-sided
        differences of the same rollout (step ``FD_STEP`` in θ's units; 0 for a fixed parameter)."""
        pred0 = online.rollout_from(state, U, y0, a0)[-1]
        psi = np.zeros((self.n_sub, self.n_par))
        for a, sub in enumerate(self.subs):
            th = self.theta[a].copy()
            for p in self._free[a]:
                h = FD_STEP if th[p] + FD_STEP <= self._hi[a, p] else -FD_STEP
                th[p] += h
                self._write(a, th)
                psi[a, p] = (online.rollout_from(state, U, y0, a0)[-1, sub["o"]] - pred0[sub["o"]]) / h
                th[p] -= h
            self._write(a)
        return pred0, psi

    # ------------------------------------------------------------------ the two hooks
    def before_step(self, online, tau: np.ndarray, y_meas: np.ndarray, a_meas, allowed: bool = True) -> None:
        """Just before the identifier's step at k with the command τ(k) and the measurement y(k)."""
        s = self.settings
        if not allowed:  # a frozen sample: the windows that contain it learn nothing
            self._windows.clear()
        else:
            for w in self._windows:
                w["u"].append(np.array(tau, dtype=float))
            if self._k % s.stride == 0 and np.all(np.isfinite(y_meas[self._outs])):
                self._windows.append({"state": online.snapshot(), "y0": np.array(y_meas, dtype=float),
                                      "a0": None if a_meas is None else np.array(a_meas, dtype=float),
                                      "u": [np.array(tau, dtype=float)]})
        self._k += 1

    def update(self, online, y_meas: np.ndarray) -> None:
        """With y(k+1) (NaN: not measured): close the windows of ``window`` samples and learn."""
        s = self.settings
        self._since += self.dt
        done = [w for w in self._windows if len(w["u"]) >= s.window]
        if not done:
            return
        self._windows = [w for w in self._windows if len(w["u"]) < s.window]
        for w in done:
            if not np.all(np.isfinite(y_meas[self._outs])):
                continue
            pred, psi = self.window_regressors(online, w["state"], np.array(w["u"]), w["y0"], w["a0"])
            lam = math.exp(-self._since / s.forgetting_time_s)
            self._since = 0.0
            for a, sub in enumerate(self.subs):
                e = float(y_meas[sub["o"]] - pred[sub["o"]])
                self._e2[a] += e * e
                self._ne[a] += 1
                if rls_update(self.theta[a], self.P[a], self._P0[a], self._lo[a], self._hi[a], psi[a], e, lam,
                              self._sig[a] ** 2, self._dead[a]):
                    self.updates += 1
                    self._write(a)
                else:
                    self.dead += 1


#: one-sided difference step of the window's parameter sensitivities (θ's units) [choice: the
#: window's prediction is nearly linear in θ; 1e-3 is far above the rollout's round-off]
FD_STEP = 1e-3


class IncrementOffset:
    """Offset-free prediction: an estimated per-sample offset d_o of each output o in
    ``offset_outputs`` that the model misses (a changed damping or thrust at the speed flown, a trim
    moment), added to the controllers' predictions as a ramp: ν̂_o(k+j) + (n_o + j) d_o at the j-th
    predicted sample (j = 1..H), n_o the samples since y_o was last measured (the identifier's own
    free run since then lacks the offset too).

    At every sample where y_o is measured, with ŷ_o the identifier's prediction of it (its free run
    over the n_o samples since y_o's last measurement: n_o = 5 for u from the 2 Hz DVL, 1 at the
    IMU's rate), the per-sample error (y_o − ŷ_o) / n_o is low-passed,

        d_o ← Π(d_o + α ((y_o − ŷ_o) / n_o − d_o)),   α = n_o Δt / T,   |d_o| ≤ ``offset_bound`` · s_y,

    with time constant T (``offset_time_s``): the disturbance model of offset-free MPC (a constant
    disturbance on the model's increment), estimated from the identifier's own prediction errors.
    **[choice, measured: docs/control.md]** The offset is added to the prediction, not written into
    the model's intercept: the increment models' lag coefficients nearly cancel (u: 1.617 − 2.116 +
    0.371 + 0.128), so a constant fed into the model's own recursion grows about quadratically (an
    intercept of 10⁻³ m/s per sample moved the 10-sample prediction of u by 0.12 m/s and p, r with it)
    and flying with it in the intercept lost every run (yaw RMSE 34–97°, 3 seeds). Kept outside,
    it moves the predicted output only, not the model's effectiveness, poles or couplings, and the
    responses (the controllers' sensitivities) are unchanged.
    """

    def __init__(self, settings: BackboneAdaptationSettings, model, dt: float):
        self.settings = s = settings
        self.dt = float(dt)
        outs = tuple(model.output_names)
        self.output_names = outs
        o_list, bounds = [], []
        for j, sm in enumerate(model.submodels):
            if sm.output not in s.offset_outputs:
                continue
            o, own = outs.index(sm.output), model._own_row(j)
            s_y = float(abs(model._RF[own, RF_SCALE])) if own >= 0 else 1.0  # y's training spread (as BackboneRLS)
            o_list.append(o)
            bounds.append(s.offset_bound * s_y)
        self._o = np.array(o_list, dtype=np.int64)
        self._bound = np.array(bounds)
        self.bind(None)

    def bind(self, online) -> None:
        """Start a new run: the offsets start at zero."""
        self.d = np.zeros(self._o.size)
        self.n = np.ones(self._o.size)  # samples since each output was last measured (after this sample's update)
        self._since = np.zeros(self._o.size)
        self.updates = 0

    def update(self, online, y_meas: np.ndarray) -> None:
        """With the measurement of this sample (NaN: not measured), before the controller predicts."""
        self._since += 1.0
        if not online.has_state:
            self.n[:] = 0.0
            self._since[:] = 0.0
            return
        pred = online.prediction
        for a, o in enumerate(self._o):
            e = y_meas[o] - pred[o]
            if not math.isfinite(e):
                self.n[a] = self._since[a]  # a free run since the last measurement
                continue
            n = max(self._since[a], 1.0)
            alpha = min(1.0, n * self.dt / self.settings.offset_time_s)
            b = self._bound[a]
            self.d[a] = min(max(self.d[a] + alpha * (e / n - self.d[a]), -b), b)
            self._since[a] = 0.0
            self.n[a] = 0.0
            self.updates += 1

    def correct(self, nu: np.ndarray) -> np.ndarray:
        """Add the offsets' ramps to predicted outputs ``nu`` (H, n_outputs), in place; returns it."""
        H = nu.shape[0]
        for a, o in enumerate(self._o):
            nu[:, o] += (self.n[a] + np.arange(1, H + 1)) * self.d[a]
        return nu

    def offsets(self) -> dict[str, float]:
        """The current offset per output (y's units per sample)."""
        return {self.output_names[o]: float(v) for o, v in zip(self._o, self.d)}

    def stats(self) -> dict[str, Any]:
        return {"offset_updates": int(self.updates), "offsets": self.offsets()}
