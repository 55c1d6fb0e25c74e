"""``hnfn_mpc``: short-horizon MPC over the identified HNFN model, a QP solved by OSQP.

Every sample k:

1. **Restart from the measurement**: the HNFN model (the controller's own on-line identifier,
   see :class:`hnfn_auv.control.model_based.HNFNPredictor`) is rolled out over H samples from
   the latest measurement under the previous plan shifted by one sample (the warm start τ̄).
2. **Linearise about that prediction**: ν(k+j+1) ≈ ν̄(k+j+1) + Σ_{i≤j} G[j−i] (τ(k+i) − τ̄(k+i)),
   G[0] = dν̂(k+1)/dτ(k) the identifier's analytic sensitivity and G[1..] the directional
   derivatives of the same rollout after an impulse at k (assumed shift-invariant over the
   horizon [choice: one rollout per input instead of one per input and sample]). The loop
   outputs z = (along-track lead, θ, ψ) and rates w = (u, θ̇, ψ̇) follow through the kinematics
   (trapezoid, φ and θ held at their measured values), so z = z̄ + Γ (τ − τ̄), w = w̄ + Γ_w (τ − τ̄)
   with Γ, Γ_w block lower-triangular Toeplitz.
3. **QP** in τ(k..k+H−1) (3H variables):

       min Σ_j Σ_l  q_l ((z_l − z_ref,l)/s_l)² + qr_l ((w_l − w_ref,l)/sr_l)²
                  + r_du Σ_j Σ_i ((τ_i(j) − τ_i(j−1))/range_i)² + r_u Σ ((τ_i − mid_i)/range_i)²
       s.t.  τ_min ≤ τ ≤ τ_max                                  (hard input limits)

   with s = (1 m, 1°, 1°), sr = (0.1 m/s, 1°/s, 1°/s), τ(−1) the last command and the
   references from the preview of the known path (``Reference.preview``; a constant reference
   without it). OSQP is set up once (fixed sparsity: dense upper triangle of P, A = I) and
   updated every sample (P values, q), warm-started with τ̄; the first move is applied (clipped
   to the limits, which the QP already satisfies to OSQP's tolerance). If OSQP does not return
   a solution the shifted plan τ̄ is applied (counted in ``stats()``).

Controller files (``type = "hnfn_mpc"``)::

    type = "hnfn_mpc"
    identifier = "model_extended.json"
    horizon = 20
    q = [1.0, 1.0, 1.0]        # surge, pitch, yaw output weights
    qr = [0.1, 0.1, 0.1]       # rate weights
    r_du = 1.0
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import scipy.sparse as sp
from numba import njit
from pydantic import Field, model_validator

from hnfn_auv.control.base import ControllerContext, Measurement, Reference, register_controller_type
from hnfn_auv.control.model_based import (
    ModelBasedSettings,
    _build,
    _file_model,
    _from_config,
    _ModelBased,
    integrate_loops,
    reference_horizon,
)

__all__ = ["MPCSettings", "HNFNMPC", "MPC_BOUNDS", "build_hnfn_mpc", "hnfn_mpc_from_config", "condensed_qp", "prediction_matrices"]

_S_Z = np.array([1.0, math.radians(1.0), math.radians(1.0)])
_S_W = np.array([0.1, math.radians(1.0), math.radians(1.0)])


class MPCSettings(ModelBasedSettings):
    """Settings of ``hnfn_mpc`` (also the fields of its controller file); the shared ones:
    :class:`~hnfn_auv.control.model_based.ModelBasedSettings`."""

    horizon: int = Field(20, ge=2, le=60, description="prediction and control horizon (samples)")
    blocks: tuple[int, ...] | None = Field(
        (1, 1, 1, 2, 3, 4, 8), description="move blocking: lengths (samples) of the blocks over which each input is held; "
        "they sum to the horizon; none = a free input every sample")
    q: tuple[float, float, float] = Field((1.0, 1.0, 1.0), description="surge, pitch, yaw output weights (per m, deg, deg)")
    qr: tuple[float, float, float] = Field((0.1, 0.1, 0.1), description="surge, pitch, yaw rate weights (per 0.1 m/s, deg/s, deg/s)")
    r_du: float = Field(1.0, gt=0, description="input-move weight (moves normalised by the input ranges)")
    r_u: float = Field(1e-4, ge=0, description="input weight about the middle of the range (normalised)")
    domain_margin: float = Field(0.05, ge=0, le=1, description="the model's input range widened by this fraction of the input's "
                                 "actuator range, away from the range's middle only (with stay_in_model_domain)")
    eps: float = Field(1e-4, gt=0, description="OSQP eps_abs = eps_rel")
    max_iter: int = Field(200, ge=10, description="OSQP iteration cap (bounds the time of one sample)")

    TUNABLE: ClassVar[tuple[str, ...]] = ("q.surge", "q.pitch", "q.yaw", "qr.surge", "qr.pitch", "qr.yaw", "r_du", "restart_gain")

    @model_validator(mode="after")
    def _blocks(self):
        if self.blocks is not None and (any(int(b) < 1 for b in self.blocks) or sum(self.blocks) != self.horizon):
            raise ValueError(f"blocks {list(self.blocks)} must be positive and sum to the horizon ({self.horizon})")
        return self

    def tunable_vector(self) -> np.ndarray:
        return np.log10(np.array([*self.q, *self.qr, self.r_du, self.restart_gain]))

    def with_vector(self, v: Sequence[float]) -> "MPCSettings":
        x = 10.0 ** np.asarray(v, dtype=float)
        if x.shape != (8,):
            raise ValueError(f"hnfn_mpc: expected 8 tunable values {self.TUNABLE}, got {x.shape}")
        return self.model_copy(update={"q": tuple(map(float, x[:3])), "qr": tuple(map(float, x[3:6])), "r_du": float(x[6]),
                                       "restart_gain": float(min(x[7], 1.0))})


#: log10 search box of the tunable vector (same order as MPCSettings.TUNABLE)
MPC_BOUNDS = np.log10(np.array([[1e-3, 10.0], [1e-2, 100.0], [1e-2, 100.0], [1e-4, 10.0], [1e-4, 10.0], [1e-4, 10.0], [1e-3, 100.0],
                                 [0.1, 1.0]]))


@njit(cache=True)
def prediction_matrices(G, C, dt, Gam, Gw):
    """Γ (z) and Γ_w (w) of the condensed prediction, (3H, nu H) each, rows loop-major (l, j),
    columns input-major (i, m), from the responses G (H, 6, nu) and the loop-rate matrix C:
    ∂w_l(k+1+j)/∂τ_i(k+m) = (C G[j−m])_li, and z integrates w by the trapezoid rule."""
    H, ny, nu = G.shape
    nl = C.shape[0]
    gw = np.zeros((H, nl, nu))
    gz = np.zeros((H, nl, nu))
    for p in range(H):
        for l in range(nl):
            for i in range(nu):
                acc = 0.0
                for o in range(ny):
                    acc += C[l, o] * G[p, o, i]
                gw[p, l, i] = acc
                prev = gw[p - 1, l, i] if p > 0 else 0.0
                gz[p, l, i] = (gz[p - 1, l, i] if p > 0 else 0.0) + 0.5 * dt * (prev + acc)
    for l in range(nl):
        for i in range(nu):
            for j in range(H):
                for m in range(H):
                    a = 0.0
                    b = 0.0
                    if j >= m:
                        a = gz[j - m, l, i]
                        b = gw[j - m, l, i]
                    Gam[l * H + j, i * H + m] = a
                    Gw[l * H + j, i * H + m] = b


def condensed_qp(Gam, Gw, ez, ew, Qz, Qw, D, d0, Rdu, Ru, mid):
    """P, q of ½ τᵀPτ + qᵀτ for the cost Σ Qz (Γτ − ez)² + Qw (Γ_w τ − ew)² + Rdu (Dτ − d0)² + Ru (τ − mid)²
    (diagonal weights as vectors)."""
    GQ = Gam.T * Qz
    GwQ = Gw.T * Qw
    DR = D.T * Rdu
    P = 2.0 * (GQ @ Gam + GwQ @ Gw + DR @ D + np.diag(Ru))
    q = -2.0 * (GQ @ ez + GwQ @ ew + DR @ d0 + Ru * mid)
    return P, q


class HNFNMPC(_ModelBased):
    """Short-horizon MPC over the on-line adapted HNFN model; see the module docstring."""

    def __init__(self, identifier, context: ControllerContext, settings: MPCSettings | None = None, name: str = "hnfn_mpc",
                 where: str = "hnfn_mpc"):
        self.settings = s = settings or MPCSettings()
        super().__init__(identifier, context, s.adapt_model, where)
        self.name = name
        H = self.H = int(s.horizon)
        n = 3 * H
        self._h = s.step_fraction * self.urange
        self._Qz = np.repeat(np.asarray(s.q, dtype=float) / _S_Z**2, H)
        self._Qw = np.repeat(np.asarray(s.qr, dtype=float) / _S_W**2, H)
        self._Rdu = np.repeat(s.r_du / self.urange**2, H)
        self._Ru = np.repeat(s.r_u / self.urange**2, H)
        self._mid = np.repeat(0.5 * (self.umin + self.umax), H)
        D = np.eye(n)
        for i in range(3):
            for j in range(1, H):
                D[i * H + j, i * H + j - 1] = -1.0
        self._D = D
        # decision variables: one value per input and block (τ = E x), input-major
        blocks = list(s.blocks) if s.blocks is not None else [1] * H
        nb = self.nb = len(blocks)
        starts = np.concatenate(([0], np.cumsum(blocks)[:-1])).astype(np.int64)
        E = np.zeros((n, 3 * nb))
        for i in range(3):
            for b, (j0, L) in enumerate(zip(starts, blocks)):
                E[i * H + j0:i * H + j0 + L, i * nb + b] = 1.0
        self._E = E
        self._first = np.concatenate([i * H + starts for i in range(3)])  # τ index of each block's first sample
        self._lo = np.repeat(self.cmin, nb)
        self._hi = np.repeat(self.cmax, nb)
        rows, cols = np.triu_indices(3 * nb)
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        self._pr, self._pc = rows[order], cols[order]
        self._setup_solver()
        self.reset()

    def _setup_solver(self) -> None:
        """OSQP set up once: the dense upper triangle of P as a fixed sparsity pattern, A = I."""
        import osqp

        s, n = self.settings, 3 * self.nb
        P0 = sp.csc_matrix((np.ones(self._pr.size), (self._pr, self._pc)), shape=(n, n))
        P0.sort_indices()
        if P0.nnz != self._pr.size:
            raise RuntimeError("hnfn_mpc: the QP's sparsity pattern was not kept")
        self._osqp = osqp.OSQP()
        self._osqp.setup(P0, np.zeros(n), sp.identity(n, format="csc"), self._lo, self._hi, verbose=False, warm_starting=True,
                         polishing=False, eps_abs=s.eps, eps_rel=s.eps, max_iter=s.max_iter, check_termination=10)
        st = osqp.SolverStatus
        # at the iteration cap the iterate is still feasible for the box (clipped below) and
        # close to the optimum; it beats falling back to the old plan
        self._solved = {int(st.OSQP_SOLVED), int(st.OSQP_SOLVED_INACCURATE), int(st.OSQP_MAX_ITER_REACHED)}

    def __getstate__(self):  # the OSQP workspace is not picklable: rebuilt on unpickling
        d = dict(self.__dict__)
        d.pop("_osqp", None)
        return d

    def __setstate__(self, d):  # unpickled: as after reset() (the model as loaded, a fresh solver)
        self.__dict__.update(d)
        self._setup_solver()
        self.reset()

    def reset(self) -> None:
        self.predictor.reset()
        if hasattr(self, "_osqp"):  # a fresh solver: a run does not depend on the one before
            self._setup_solver()
        self._plan = np.tile(self.u_start, (self.H, 1))  # (H, nu), identifier order
        self._last = self._plan[0].copy()
        self.n_fallback = 0
        self.n_steps = 0
        self._k = 0
        self._G = np.zeros((self.H, 6, 3))
        self._reset_trust()
        self.last: dict[str, Any] = {}

    @property
    def preview_steps(self) -> int:
        """Samples of ``Reference.preview`` this controller uses (the runner passes that many)."""
        return self.H

    def stats(self) -> dict[str, Any]:
        return {"steps": self.n_steps, "qp_fallbacks": self.n_fallback, **super().stats()}

    # tuning interface -------------------------------------------------------------------
    def tunable_parameters(self) -> np.ndarray:
        """log10 of the tunable weights (names ``MPCSettings.TUNABLE``, box ``MPC_BOUNDS``)."""
        return self.settings.tunable_vector()

    def with_parameters(self, v: Sequence[float]) -> "HNFNMPC":
        return HNFNMPC(self.predictor.template, self.context, self.settings.with_vector(v), self.name)

    # ------------------------------------------------------------------------------------
    def linearise(self, measurement: Measurement, reference: Reference) -> dict[str, np.ndarray]:
        """Everything the QP of this sample is built from (the predictor must have observed the measurement)."""
        H = self.H
        tau_bar = np.vstack([self._plan[1:], self._plan[-1:]])
        z0, w0, C = self._loops_now(measurement, reference)
        zr, wr = reference_horizon(reference, z0[2], H, self.dt)
        d = self.estimation.disturbance()  # offset-free: the model is fed plan + disturbance estimate
        tau_in = tau_bar + d if d.size else tau_bar
        nu_bar, G = self.predictor.responses(tau_in, self._fd_step(tau_bar[0]), held=False, G=self._G, which=self._which())
        nu_bar = self.estimation.prediction(nu_bar, measurement)  # over ground; measured, held, outside the model's domain
        G = self._trusted(G, C)
        W_bar = nu_bar @ C.T  # (H, 3)
        z_bar = integrate_loops(z0, w0, W_bar, wr[:, 0], self.dt)
        Gam = np.empty((3 * H, 3 * H))
        Gw = np.empty((3 * H, 3 * H))
        prediction_matrices(G, C, self.dt, Gam, Gw)
        return {"tau_bar": tau_bar, "nu_bar": nu_bar, "G": G, "z_bar": z_bar, "w_bar": W_bar, "z_ref": zr, "w_ref": wr,
                "Gam": Gam, "Gw": Gw}

    def qp(self, lin: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """P, q of this sample's QP in the decision variables x (one value per input and block,
        input-major; τ = E x, τ_i(j) at i H + j)."""
        tb = lin["tau_bar"].T.ravel()
        ez = (lin["z_ref"] - lin["z_bar"]).T.ravel() + lin["Gam"] @ tb
        ew = (lin["w_ref"] - lin["w_bar"]).T.ravel() + lin["Gw"] @ tb
        d0 = np.zeros(3 * self.H)
        d0[:: self.H] = self._last
        P, q = condensed_qp(lin["Gam"], lin["Gw"], ez, ew, self._Qz, self._Qw, self._D, d0, self._Rdu, self._Ru, self._mid)
        if self.settings.blocks is None:
            return P, q
        E = self._E
        return E.T @ P @ E, E.T @ q

    def solve_qp(self, P: np.ndarray, q: np.ndarray, x0: np.ndarray) -> np.ndarray | None:
        """OSQP on this sample's P, q with the box of the limits, warm-started at ``x0``; None if
        OSQP returns no usable solution."""
        self.last = {}
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(q))):
            return None
        self._osqp.update(Px=P[self._pr, self._pc], q=q)
        self._osqp.warm_start(x=x0)
        res = self._osqp.solve(raise_error=False)
        self.last = {"status": res.info.status, "iterations": res.info.iter}
        if int(res.info.status_val) in self._solved and res.x is not None and np.all(np.isfinite(res.x)):
            return np.asarray(res.x, dtype=float)
        return None

    def step(self, measurement: Measurement, reference: Reference, dt: float) -> np.ndarray:
        pr = self.predictor
        measurement = self._observe(measurement)
        lin = self.linearise(measurement, reference)
        P, q = self.qp(lin)
        H = self.H
        x0 = lin["tau_bar"].T.ravel()[self._first]
        x = self.solve_qp(P, q, x0)
        if x is None:
            self.n_fallback += 1
            x = x0
        x = np.minimum(np.maximum(x, self._lo), self._hi)
        plan = (self._E @ x).reshape(3, H).T.copy()
        plan[0] = self._apply_filter(plan[0])  # a supervisor's hook (control/supervisor.py)
        self._plan = plan
        self._last = plan[0].copy()
        self.n_steps += 1
        self.estimation.learn(pr, plan[0], self.cmin, self.cmax)
        self.last.update(lin=lin, plan=plan)
        return self._to_outputs(plan[0])


def build_hnfn_mpc(identifier, context: ControllerContext, settings: MPCSettings | Mapping[str, Any] | None = None,
                   name: str = "hnfn_mpc") -> HNFNMPC:
    """The MPC over an identified HNFN model (file path, CoupledIdentifier or OnlineIdentifier)."""
    return _build(HNFNMPC, MPCSettings, identifier, context, settings, name)


MPCFile = _file_model(MPCSettings, "hnfn_mpc")


def hnfn_mpc_from_config(cfg: Mapping[str, Any], context: ControllerContext, source: str = "<config>") -> HNFNMPC:
    return _from_config(HNFNMPC, MPCSettings, MPCFile, cfg, context, source)


register_controller_type("hnfn_mpc", hnfn_mpc_from_config)
