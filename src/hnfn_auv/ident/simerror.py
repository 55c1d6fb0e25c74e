"""Simulation-error training of the backbone family (linear backbone + HNFN residual).

A model used in free run or SSPM should be fitted for the error it makes there, not for the
one-step error. Here the sub-models of a :class:`~hnfn_auv.ident.identifier.CoupledIdentifier`
are simulated in *windows* (multiple shooting: every window starts from measured outputs and
then feeds back its own predictions; a window as long as the record is the free run), and the
parameters that enter the prediction linearly — the backbone's intercept and coefficients and
the residual HNFN's consequents W — are fitted to the windowed simulation error by
Levenberg–Marquardt with the exact gradient *through the recursion* (forward sensitivities:
dŷ(k+1)/dθ = ∂f/∂θ + Σ_lag ∂f/∂ỹ(k−lag) · dỹ(k−lag)/dθ). With ``antecedents`` the residual
HNFN's centres and log-widths join θ (the antecedent stages, ``ANTECEDENT_STAGES``; widths
bounded, a ridge toward the structure stage's placement); otherwise they stay as the structure
stage placed them.

One sub-model is trained at a time (block coordinates): its gradient follows its own output
through the recursion and holds the other outputs' simulated values fixed, so it is the exact
gradient for a single-output model and a block-diagonal Gauss–Newton step for a coupled one.
Every trial is simulated by the same prediction as :meth:`CoupledIdentifier.predict` (the
compiled kernel below reproduces ``ident.kernels.coupled_step`` without its on-line part;
tests check both the equality of the free run and the gradient against finite differences).

Why a small hand-written Levenberg–Marquardt loop and not ``scipy.optimize.least_squares``:
the cost of one iteration is dominated by JᵀJ (normal equations, BLAS), about 4–10× cheaper
than the SVD / QR of the full Jacobian the scipy solvers use, and the loop adds the ridge of
the consequents and a bounded number of simulations per stage, so the training time of
``hnfn-auv identify`` stays predictable.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hnfn_auv.hnfn.kernels import _input_gradient_ws, forward_details_r, output_gradients_ws
from hnfn_auv.ident.kernels import (KIND_PRODUCT, RF_LIN, RI_KIND, SF_LIN0, clip_prediction, edge_distance, product_output_derivative, sub_hnfn,
                                    sub_regressors)

__all__ = ["window_plan", "simulate_windows", "free_run", "train_simulation_error", "train_schedule", "supports", "LM_ITERATIONS",
           "TRAIN_STAGES", "ANTECEDENT_STAGES", "FREE_RUN_ROWS", "FREE_RUN_WINDOW", "SIGMA_MIN"]

LM_ITERATIONS = 5      # Levenberg–Marquardt iterations per sub-model and window stage [choice]
LM_RETRIES = 4         # damping increases per iteration before it gives up [choice]
LM_MU0 = 1e-3          # the initial damping (relative to diag JᵀJ) [choice]
# with the antecedents the problem is far more nonlinear: a larger initial damping and more
# increases before an iteration gives up [choice: measured 2026-12-16 on N–P 4's estimation
# records, with 1e-3 and 4 every antecedent trial was rejected, docs/benchmarks.md]
LM_MU0_ANTECEDENTS = 1e-2
LM_RETRIES_ANTECEDENTS = 10
_NO_AUX = np.zeros(0)   # the trained models have no aux states (``supports``)
SIGMA_MIN = 0.1        # the smallest width (normalised units) the antecedent training may reach [choice: a quarter of the smaller σ_init of the candidates]
SIGMA_MAX = 100.0      # and the largest (a rule that wide is flat over the clip range; bounds the step) [choice]
NORMAL_ROWS = 4000     # rows of the Gauss–Newton matrix JᵀJ at most (evenly strided) [choice: bounds the cost]
# The training schedule of the cross-validated selection (``train_schedule``): windows that grow
# to the full record, (window, Levenberg–Marquardt iterations) per stage, None = the free run.
# [choice: the model is used in free run, so the training ends on the free-run error; the short
# windows first are a continuation path — their error surface is smoother and has fewer poor
# local minima than the free run's — not alternative models]
TRAIN_STAGES: tuple = ((10, 8), (40, 8), (160, 8), (None, 8))
# The antecedent stages: after ``TRAIN_STAGES``, the residual HNFNs' centres and widths are trained
# with everything else, on the longest window and then the free run [choice: a continuation of the
# schedule from its end point, where the consequents are already fitted for the simulation error;
# the cross-validated selection decides whether the result is used, ``crossval.ANTECEDENT``]
ANTECEDENT_STAGES: tuple = ((160, 8), (None, 8))
# On a long record the free-run stage simulates windows of ``FREE_RUN_WINDOW`` samples, evenly
# strided, about ``FREE_RUN_ROWS`` rows in all, instead of the whole record (``train_schedule``,
# ``free_run_rows``); the stability guard still runs the whole free run [choice: the cost of a
# stage bounded for every record; 2000 samples is many times the memory of the records we have]
FREE_RUN_ROWS = 6000
FREE_RUN_WINDOW = 2000


@njit(cache=True)
def _predict_sub(j, SI, SF, RI, RF, cf, sf, wf, hy, hu, x, want, gW, gx, phi, dphi, Lw, Fw, Fnw, yjw, inside, raw, dvec):
    """Prediction of sub-model j from the histories (as ``coupled_step`` step 3); with ``want``
    the HNFN's dŷ/dW (gW) and dŷ/dx (gx) too. ``inside[q]`` = 0.0 where x_q was clipped (the
    regressors, the continuation beyond the range and the prediction guard are
    :mod:`hnfn_auv.ident.kernels`' own; the Jacobian (``want``) is that of the clipped model,
    which is why a continued model is not trained, ``train_simulation_error``).
    Returns (prediction, y-clip acted, HNFN active, the HNFN's normalised output); the
    normalised firing strengths and rule outputs stay in ``Fnw``, ``yjw``."""
    o = SI[j, 0]
    N = SI[j, 7]  # the regressors the HNFN reads (the others enter the backbone only)
    R = SI[j, 2]
    M = 4 * N
    c, s, W = sub_hnfn(SI, cf, sf, wf, j, N)
    lin, _ = sub_regressors(SI, SF, RI, RF, j, hy, hu, _NO_AUX, x, inside, raw)
    nonzero = False
    for m in range(M * R):
        if W.ravel()[m] != 0.0:
            nonzero = True
            break
    yn = 0.0
    ext = nonzero and not want and edge_distance(SF, RF, j, SI[j, 4], N, x, raw, inside, dvec)
    if ext:  # the tangent plane at the edge of the range: HNFN(x_c) + ∇HNFN(x_c)·(x − x_c)
        yn = _input_gradient_ws(x[:N], c, s, W, R, SF[j, 0], SF[j, 1], gx[:N], phi[:M], dphi[:M, :N], Lw[:R, :N], Fw[:R],
                                Fnw[:R], yjw[:R])
        for q in range(N):
            yn += gx[q] * dvec[q]
    elif nonzero:
        if want:
            yn = output_gradients_ws(x[:N], c, s, W, R, SF[j, 0], SF[j, 1], gW[:M, :R], gx[:N], phi[:M], dphi[:M, :N],
                                     Lw[:R, :N], Fw[:R], Fnw[:R], yjw[:R])
        else:
            yn, _ = forward_details_r(x[:N], c, s, W, R, SF[j, 0], SF[j, 1], phi[:M], Lw[:R, :N], Fw[:R], Fnw[:R], yjw[:R])
    b = hy[0, o] if SI[j, 3] == 1 else 0.0
    p = b + lin + SF[j, 2] + SF[j, 3] * yn
    p, acted = clip_prediction(SI, SF, RI, RF, j, p)
    return p, acted, nonzero, yn


@njit(cache=True, nogil=True)  # nogil: the cross-validation trains folds on threads (crossval.CV_WORKERS)
def simulate_windows(SI, SF, RI, RF, cf, sf, wf, U, Y, starts, ends, L, poff, npar, P, J):
    """Simulate every window; row r of ``P`` (n_rows, ny) is ŷ(k+1) of step k, windows in order.

    Window w starts at step ``starts[w]`` from the measured histories Y, U at ``starts[w]``−0..L−1
    and predicts ŷ(k+1) for k = starts[w] .. ends[w]−1 from its own predictions. If ``J`` has
    columns, sub-model j with ``npar[j]`` > 0 gets its block ``J[r, poff[j]:poff[j]+npar[j]]`` =
    dŷ_o(k+1)/dθ_j (o = SI[j, 0]; θ_j = [intercept, coefficient of each regressor, W.ravel() if
    npar[j] > N + 1, then centres c.ravel() and log-widths log σ.ravel() if npar[j] > N + 1 + W.size])
    through its own output's recursion. Returns the number of predictions (of
    any output) held by the y clip.
    """
    n_sub = SI.shape[0]
    ny = Y.shape[1]
    nu = U.shape[1]
    Nmax = 1
    Rmax = 1
    for j in range(n_sub):
        Nmax = max(Nmax, SI[j, 1])
        Rmax = max(Rmax, SI[j, 2])
    Mmax = 4 * Nmax
    hy = np.empty((L, ny))
    hu = np.empty((L, nu))
    x = np.empty(Nmax)
    gW = np.zeros((Mmax, Rmax))
    gx = np.zeros(Nmax)
    phi = np.empty(Mmax)
    dphi = np.empty((Mmax, Nmax))
    Lw = np.empty((Rmax, Nmax))
    Fw = np.empty(Rmax)
    Fnw = np.empty(Rmax)
    yjw = np.empty(Rmax)
    inside = np.ones(Nmax)
    raw = np.empty(Nmax)
    dvec = np.zeros(Nmax)
    pred = np.empty(ny)
    jac = J.shape[1] > 0
    ptot = J.shape[1]
    Sens = np.zeros((L, max(ptot, 1)))
    g = np.zeros(max(ptot, 1))
    row = 0
    count = 0
    for w in range(starts.shape[0]):
        s0 = starts[w]
        for l in range(L):
            for i in range(ny):
                hy[l, i] = Y[s0 - l, i]
            for i in range(nu):
                hu[l, i] = U[s0 - l, i]
        if jac:
            for l in range(L):
                for p_ in range(ptot):
                    Sens[l, p_] = 0.0
        for k in range(s0, ends[w]):
            if k > s0:
                for l in range(L - 1, 0, -1):
                    for i in range(ny):
                        hy[l, i] = hy[l - 1, i]
                    for i in range(nu):
                        hu[l, i] = hu[l - 1, i]
                for i in range(ny):
                    hy[0, i] = pred[i]
                for i in range(nu):
                    hu[0, i] = U[k, i]
            for j in range(n_sub):
                want = jac and npar[j] > 0
                p, acted, active, yn_j = _predict_sub(j, SI, SF, RI, RF, cf, sf, wf, hy, hu, x, want, gW, gx, phi, dphi,
                                                Lw, Fw, Fnw, yjw, inside, raw, dvec)
                if acted:
                    count += 1
                if want:
                    o = SI[j, 0]
                    N = SI[j, 1]
                    Nh = SI[j, 7]
                    R = SI[j, 2]
                    ro = SI[j, 4]
                    a = poff[j]
                    nj = npar[j]
                    if acted:
                        for p_ in range(nj):
                            g[a + p_] = 0.0
                    else:
                        g[a] = 1.0
                        for q in range(N):
                            g[a + 1 + q] = raw[q]  # the value the backbone read (a product term clipped to its range)
                        nW = 4 * Nh * R if nj > N + 1 else 0
                        if nW:
                            for m in range(4 * Nh):
                                for r in range(R):
                                    g[a + N + 1 + m * R + r] = SF[j, 3] * gW[m, r] if active else 0.0
                        if nj > N + 1 + nW:
                            # the antecedents: centres c (R, Nh) then log-widths log σ (R, Nh);
                            # dŷ/dc = Fn_r (y_r − ŷ)(x − c)/v, dŷ/dlog σ = Fn_r (y_r − ŷ) σ² (x − c)²/v², v = σ² + eps
                            ca, sa, _ = sub_hnfn(SI, cf, sf, wf, j, Nh)
                            ac = a + N + 1 + nW
                            asg = ac + R * Nh
                            for r in range(R):
                                dr = SF[j, 3] * Fnw[r] * (yjw[r] - yn_j) if active else 0.0
                                for i in range(Nh):
                                    sv = sa[r, i] * sa[r, i]
                                    v = sv + SF[j, 0]
                                    d = x[i] - ca[r, i]
                                    g[ac + r * Nh + i] = dr * d / v
                                    g[asg + r * Nh + i] = dr * sv * d * d / (v * v)
                        # through the recursion: the sub-model's own fed-back output
                        for q in range(N):
                            kq = RI[ro + q, 0]
                            if kq == 1 and RI[ro + q, 1] == o:
                                coef = RF[ro + q, 2]
                                if active and q < Nh and inside[q] != 0.0:
                                    coef += SF[j, 3] * gx[q] / RF[ro + q, 1]
                                lag = RI[ro + q, 2]
                                for p_ in range(nj):
                                    g[a + p_] += coef * Sens[lag, a + p_]
                            elif kq >= KIND_PRODUCT and RF[ro + q, 2] != 0.0:
                                # a product term of ỹ_o(k) (lag 0; the backbone reads it, the HNFN does not)
                                coef = RF[ro + q, 2] * product_output_derivative(kq, RI[ro + q, 1], RI[ro + q, 2], o, raw[q],
                                                                                 hy, hu)
                                if coef != 0.0:
                                    for p_ in range(nj):
                                        g[a + p_] += coef * Sens[0, a + p_]
                        if SI[j, 3] == 1:
                            for p_ in range(nj):
                                g[a + p_] += Sens[0, a + p_]
                    for p_ in range(nj):
                        J[row, a + p_] = g[a + p_]
                pred[SI[j, 0]] = p
            if jac:
                for l in range(L - 1, 0, -1):
                    for p_ in range(ptot):
                        Sens[l, p_] = Sens[l - 1, p_]
                for p_ in range(ptot):
                    Sens[0, p_] = g[p_]
            for i in range(ny):
                P[row, i] = pred[i]
            row += 1
    return count


def supports(model) -> bool:
    """Whether the windowed simulation reproduces ``model``: every regressor an input, an output or
    a product term (``ident.kernels``' kinds 0, 1 and 3-8); models with aux states (the only ones
    with aux regressors, kinds 2 and 9) keep the pseudo-linear training only."""
    return not model.n_aux


def window_plan(n: int, L: int, window: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Starts and ends of the windows over one record of n samples: consecutive windows of
    ``window`` steps from step L−1 (the first with a full measured history); None = one window
    over the whole record (the free run of ``CoupledIdentifier.predict``)."""
    first = L - 1
    if n - 1 <= first:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if window is None:
        return np.array([first], dtype=np.int64), np.array([n - 1], dtype=np.int64)
    starts = np.arange(first, n - 1, int(window), dtype=np.int64)
    ends = np.minimum(starts + int(window), n - 1).astype(np.int64)
    return starts, ends


class _Problem:
    """The windowed simulation of the sub-models ``subs`` over every record, as residuals of their
    parameters θ = [θ_j for j in subs] (each block: intercept, coefficients, W if the residual
    HNFN is not zero, and with ``antecedents`` its centres and log-widths)."""

    def __init__(self, model, recs, window, subs, max_rows=None, antecedents=False):
        self.m = model
        self.antecedents = bool(antecedents)
        self.subs = list(subs)
        self.L = model.max_lag + 1
        self.plans = []
        n_total = sum(max(U.shape[0] - self.L, 0) for U, _, _ in recs)
        # windows (not the free run) may be thinned to an evenly strided subset of about max_rows rows
        stride = max(1, int(np.ceil(n_total / max_rows))) if (window is not None and max_rows) else 1
        for U, Y, _ in recs:
            st, en = window_plan(U.shape[0], self.L, window)
            # a window needs a finite measured history
            ok = np.array([np.all(np.isfinite(Y[s - self.L + 1:s + 1])) for s in st], dtype=bool) if st.size else st.astype(bool)
            st, en = st[ok][::stride], en[ok][::stride]
            if st.size:
                tgt = np.concatenate([Y[s + 1:e + 1] for s, e in zip(st, en)])
                self.plans.append((np.ascontiguousarray(U), np.ascontiguousarray(np.where(np.isfinite(Y), Y, 0.0)), st, en, tgt))
        Yall = np.vstack([Y for _, Y, _ in recs])
        sd = np.nanstd(Yall, axis=0)
        sd[~(sd > 0)] = 1.0
        self.sd = sd
        n_sub = len(model.submodels)
        self.poff = np.zeros(n_sub, dtype=np.int64)
        self.npar = np.zeros(n_sub, dtype=np.int64)
        self.nlin, self.nw, self.nant, self.pure, self.out, self.frozen = {}, {}, {}, {}, {}, {}
        off = 0
        for j in self.subs:
            N = len(model.submodels[j].regressors)
            R = model.models_[j].centers_.shape[0]
            self.pure[j] = not np.any(model.models_[j].weights_)
            self.nlin[j] = N + 1
            self.out[j] = model.output_names.index(model.submodels[j].output)
            self.poff[j] = off
            self.nw[j] = 0 if self.pure[j] else int(model.models_[j].weights_.size)
            self.nant[j] = 2 * int(model.models_[j].centers_.size) if (self.antecedents and self.nw[j]) else 0
            self.npar[j] = N + 1 + self.nw[j] + self.nant[j]
            # product terms the structure left out (coefficient 0) stay out: their columns of the
            # Jacobian are zeroed, so the Levenberg–Marquardt step never moves them
            ro = int(model._SI[j, 4])
            self.frozen[j] = np.array([1 + q for q in range(N) if model._RI[ro + q, RI_KIND] >= KIND_PRODUCT
                                       and model._RF[ro + q, RF_LIN] == 0.0], dtype=np.int64)
            off += int(self.npar[j])
        self.n_par = off
        tg = np.vstack([p[4] for p in self.plans]) if self.plans else np.zeros((0, model.n_outputs))
        self.mask = {j: np.isfinite(tg[:, self.out[j]]) for j in self.subs}

    def block(self, j) -> slice:
        return slice(int(self.poff[j]), int(self.poff[j] + self.npar[j]))

    def get(self) -> np.ndarray:
        m = self.m
        th = np.empty(self.n_par)
        for j in self.subs:
            _, N, R, _, ro, co, wo, nh = m._SI[j]
            b = th[self.block(j)]
            b[0] = m._SF[j, SF_LIN0]
            b[1:N + 1] = m._RF[ro:ro + N, RF_LIN]
            if not self.pure[j]:
                b[N + 1:N + 1 + self.nw[j]] = m._wf[wo:wo + 4 * nh * R]
            if self.nant[j]:
                a = N + 1 + self.nw[j]
                b[a:a + R * nh] = m._cf[co:co + R * nh]
                b[a + R * nh:] = np.log(m._sf[co:co + R * nh])
        return th

    def set(self, th: np.ndarray) -> None:
        m = self.m
        for j in self.subs:
            _, N, R, _, ro, co, wo, nh = m._SI[j]
            b = th[self.block(j)]
            m._SF[j, SF_LIN0] = b[0]
            m._RF[ro:ro + N, RF_LIN] = b[1:N + 1]
            if not self.pure[j]:
                m._wf[wo:wo + 4 * nh * R] = b[N + 1:N + 1 + self.nw[j]]
            if self.nant[j]:
                a = N + 1 + self.nw[j]
                m._cf[co:co + R * nh] = b[a:a + R * nh]
                m._sf[co:co + R * nh] = np.exp(b[a + R * nh:])

    def run(self, jac: bool):
        """Residuals {j: normalised window errors of sub-model j's output}, Jacobian blocks
        {j: d residual / d θ_j} (if ``jac``) and the y-clip count."""
        m = self.m
        Ps, Js, clip = [], [], 0
        for U, Y, st, en, tgt in self.plans:
            n_rows = int(np.sum(en - st))
            P = np.empty((n_rows, m.n_outputs))
            J = np.empty((n_rows, self.n_par)) if jac else np.empty((0, 0))
            clip += simulate_windows(m._SI, m._SF, m._RI, m._RF, m._cf, m._sf, m._wf, U, Y, st, en, self.L,
                                     self.poff, self.npar, P, J)
            Ps.append(P - tgt)
            if jac:
                Js.append(J)
        D = np.vstack(Ps) if Ps else np.zeros((0, m.n_outputs))
        Jall = np.vstack(Js) if jac and Js else None
        res, jb = {}, {}
        for j in self.subs:
            o, mk = self.out[j], self.mask[j]
            res[j] = D[mk, o] / self.sd[o]
            if jac:
                jb[j] = Jall[mk][:, self.block(j)] / self.sd[o]
                jb[j][:, self.frozen[j]] = 0.0
        return res, jb, clip


def train_simulation_error(model, recs, window, iterations: int = LM_ITERATIONS, subs=None, max_rows=None,
                           antecedents: bool = False, anchor=None) -> dict:
    """Levenberg–Marquardt on the windowed simulation error (module docstring), all sub-models
    together with a block-diagonal Gauss–Newton matrix (each block: one sub-model's parameters
    against its own output's error; exact for a single output). A trial is kept if it lowers
    the total cost. The model's packed arrays are changed in place and written back into
    ``lin_`` and the HNFNs' ``weights_``. Returns per output the cost before and after (mean
    square of the normalised window error, ridge term included). ``subs``: train only these
    sub-models (default all); ``max_rows``: thin the windows to about that many rows;
    ``antecedents``: the residual HNFNs' centres and log-widths are trained too, with the
    consequents' relative ridge pulling them toward ``anchor`` ({sub-model: [c.ravel(), log
    σ.ravel()]}, default their values at the start) — the structure stage's placement is the
    prior, as zero is the consequents' — every trial's widths held in [``SIGMA_MIN``,
    ``SIGMA_MAX``] and its centres inside the regressors' clip range ±x_clip, where the HNFN's
    inputs live."""
    if not supports(model):
        raise ValueError("simulation-error training: models with aux states are not supported (input, output and product regressors are)")
    if model.x_extrap:
        raise ValueError("simulation-error training: the model continues its residual beyond the training range "
                         "(x_extrap); it is trained clipped and continued afterwards")
    pb = _Problem(model, recs, window, range(len(model.submodels)) if subs is None else subs, max_rows, antecedents)
    subs = [j for j in pb.subs if pb.mask[j].sum() >= pb.npar[j] + 10]
    if not pb.plans or not subs:
        return {}
    th = pb.get()
    res, jb, _ = pb.run(True)
    if not all(np.all(np.isfinite(res[j])) and np.all(np.isfinite(jb[j])) for j in subs):
        return {}
    lam, nrow = {}, {}
    for j in subs:
        nl = pb.nlin[j]
        nrow[j] = res[j].size
        lam[j] = float(getattr(model.models_[j], "ridge", 1e-6)) * float(np.mean(np.sum(jb[j][:, nl:nl + pb.nw[j]] ** 2, axis=1))) \
            if pb.nw[j] else 0.0
    wpart = {j: slice(pb.nlin[j], pb.nlin[j] + pb.nw[j]) for j in subs}  # the consequents (the ridge's part)
    apart = {j: slice(pb.nlin[j] + pb.nw[j], int(pb.npar[j])) for j in subs}  # the antecedents
    a0 = {j: (np.asarray(anchor[j], dtype=float) if anchor is not None and j in anchor else th[pb.block(j)][apart[j]].copy())
          for j in subs if pb.nant[j]}
    lam_a = {j: float(getattr(model.models_[j], "ridge", 1e-6)) * float(np.mean(np.sum(jb[j][:, apart[j]] ** 2, axis=1)))
             for j in a0}
    lo, hi = _antecedent_bounds(pb, subs)
    if lo is not None:  # the start is always feasible
        lo, hi = np.minimum(lo, th), np.maximum(hi, th)

    def costs(res_, th_):
        out = {}
        for j in subs:
            w = th_[pb.block(j)][wpart[j]]
            out[j] = float(res_[j] @ res_[j]) + lam[j] * float(w @ w)
            if j in a0:
                da = th_[pb.block(j)][apart[j]] - a0[j]
                out[j] += lam_a[j] * float(da @ da)
            out[j] /= nrow[j]
        return out

    def total(cs):
        return float(sum(cs.values())) if all(np.isfinite(v) for v in cs.values()) else np.inf

    c0 = c = costs(res, th)
    sub_rows = {j: _rows(nrow[j]) for j in subs}
    mu = LM_MU0_ANTECEDENTS if lo is not None else LM_MU0
    retries = LM_RETRIES_ANTECEDENTS if lo is not None else LM_RETRIES
    for _ in range(iterations):
        c_prev = total(c)
        systems = {}
        for j in subs:
            nl, Jj, rj = pb.nlin[j], jb[j][sub_rows[j]], res[j][sub_rows[j]]
            f = nrow[j] / rj.size  # the normal equations of a row subset, scaled to all rows
            H = f * (Jj.T @ Jj)
            g = f * (Jj.T @ rj)
            if pb.nw[j]:
                idx = np.arange(nl, nl + pb.nw[j])
                H[idx, idx] += lam[j]
                g[wpart[j]] += lam[j] * th[pb.block(j)][wpart[j]]
            if j in a0:
                idx = np.arange(apart[j].start, apart[j].stop)
                H[idx, idx] += lam_a[j]
                g[apart[j]] += lam_a[j] * (th[pb.block(j)][apart[j]] - a0[j])
            d = np.diag(H).copy()
            d[~(d > 0)] = 1.0
            systems[j] = (H, g, d)
        improved = False
        for _ in range(retries):
            trial = th.copy()
            try:
                for j, (H, g, d) in systems.items():
                    trial[pb.block(j)] += np.linalg.solve(H + mu * np.diag(d), -g)
                if lo is not None:
                    np.clip(trial, lo, hi, out=trial)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            pb.set(trial)
            c_t = costs(pb.run(False)[0], trial)
            if total(c_t) < total(c):
                th, c = trial, c_t
                mu = max(mu / 3.0, 1e-9)
                improved = True
                break
            mu *= 4.0
        pb.set(th)
        if not improved or total(c) > (1.0 - 1e-4) * c_prev:
            break
        res, jb, _ = pb.run(True)
    _write_back(model)
    return {model.submodels[j].output: {"cost_before": c0[j], "cost_after": c[j]} for j in subs}


def train_schedule(model, recs, stages=TRAIN_STAGES, max_rows=None, antecedents: bool = False,
                   free_run_rows: int | None = None) -> list[dict]:
    """Simulation-error training of ``model`` on ``recs`` through ``stages`` ((window, iterations)
    each; None = the free run), every stage starting from the model kept so far, with the
    **stability guard**: a stage is kept only if the free run over ``recs`` stays finite and the
    prediction guard holds it no more often than before the stage (a model whose free run sticks
    at the clip or diverges is never accepted). ``max_rows`` thins the windows (not the free
    run); ``antecedents`` trains the residual HNFNs' centres and widths too; ``free_run_rows``:
    on records of more rows than that the free-run stage is trained on windows of
    ``FREE_RUN_WINDOW`` samples, about ``free_run_rows`` rows (the guard is always the whole free
    run). Returns per stage {window, kept, guard (free-run predictions held), cost, antecedents}."""
    out = []
    clip0, ok0 = _guard(model, recs)
    L = model.max_lag + 1
    n_rows = sum(max(U.shape[0] - L, 0) for U, _, _ in recs)
    capped = free_run_rows is not None and n_rows > free_run_rows
    anchor = _antecedents(model) if antecedents else None
    for w, it in stages:
        old_lin = [l.copy() for l in model.lin_]
        old = [(m.weights_, m.centers_, m.sigmas_) for m in model.models_]  # _write_back makes new arrays
        # the free run on capped windows of a long record; ``max_rows`` thins the windows only
        win, rows = (FREE_RUN_WINDOW, free_run_rows) if (w is None and capped) else (w, None if w is None else max_rows)
        cost = train_simulation_error(model, recs, win, it, max_rows=rows, antecedents=antecedents, anchor=anchor)
        model._pack()
        clip1, ok1 = _guard(model, recs)
        kept = ok1 and (clip1 <= clip0 or not ok0)
        if kept:
            clip0, ok0 = clip1, ok1
        else:
            model.lin_ = old_lin
            for m, (W, c, sg) in zip(model.models_, old):
                m.weights_, m.centers_, m.sigmas_ = W, c, sg
            model._pack()
        out.append({"window": "free_run" if w is None else int(w), "kept": bool(kept), "guard_free_run": int(clip1),
                    "cost": cost, "antecedents": bool(antecedents), **({"rows_capped": int(free_run_rows)} if w is None and capped else {})})
    return out


def _antecedents(model) -> dict:
    """{sub-model: [c.ravel(), log σ.ravel()]} of the residual HNFNs (the anchor of the antecedent stages)."""
    return {j: np.concatenate([np.ravel(h.centers_), np.log(np.ravel(h.sigmas_))]) for j, h in enumerate(model.models_)}


def _guard(model, recs) -> tuple[int, bool]:
    """(free-run predictions over ``recs`` held by the y clip, every free-run prediction finite)."""
    L = model.max_lag + 1
    clip, ok = 0, True
    for U, Y, _ in recs:
        if not np.all(np.isfinite(Y[:L])):
            continue
        P, c = free_run(model, U, Y)
        clip += c
        ok = ok and bool(np.all(np.isfinite(P)))
    return clip, ok


def _rows(n: int) -> np.ndarray:
    """Rows of the normal equations: all, or ``NORMAL_ROWS`` evenly strided ones (the cost of
    every trial is always the full simulation error; only the Gauss–Newton matrix is sampled)."""
    if n <= NORMAL_ROWS:
        return np.arange(n)
    return np.linspace(0, n - 1, NORMAL_ROWS).astype(np.int64)


def _write_back(model) -> None:
    """Copy the packed linear coefficients, consequents and antecedents back into ``lin_`` and the
    HNFNs' ``weights_``, ``centers_``, ``sigmas_`` (new arrays: an HNFN shared with other
    candidates is never changed in place)."""
    for j, sm in enumerate(model.submodels):
        _, N, R, _, ro, co, wo, nh = model._SI[j]
        model.lin_[j] = np.concatenate([[model._SF[j, SF_LIN0]], model._RF[ro:ro + N, RF_LIN]])
        h = model.models_[j]
        h.weights_ = np.ascontiguousarray(model._wf[wo:wo + 4 * nh * R].reshape(4 * nh, R)).copy()
        if R * nh:
            h.centers_ = model._cf[co:co + R * nh].reshape(R, nh).copy()
            h.sigmas_ = model._sf[co:co + R * nh].reshape(R, nh).copy()


def _antecedent_bounds(pb, subs):
    """Elementwise bounds of θ for the trained antecedents (None if there are none): log σ ≥
    log ``SIGMA_MIN`` and ≤ log ``SIGMA_MAX``, centres within ±x_clip (unbounded if the model does not clip)."""
    if not any(pb.nant[j] for j in subs):
        return None, None
    lo = np.full(pb.n_par, -np.inf)
    hi = np.full(pb.n_par, np.inf)
    xc = float(pb.m.x_clip)
    for j in subs:
        if not pb.nant[j]:
            continue
        a = int(pb.poff[j]) + pb.nlin[j] + pb.nw[j]
        h = pb.nant[j] // 2
        if xc > 0:
            lo[a:a + h], hi[a:a + h] = -xc, xc
        lo[a + h:a + 2 * h] = np.log(SIGMA_MIN)
        hi[a + h:a + 2 * h] = np.log(SIGMA_MAX)
    return lo, hi


def free_run(model, U, Y) -> tuple[np.ndarray, int]:
    """The compiled free run of ``model`` over one record from its first ``max_lag + 1`` measured
    samples: ŷ of the samples after them ((n − max_lag − 1, n_outputs); the rows of ``predict``
    in free run from that sample on) and how many predictions the y clip held."""
    L = model.max_lag + 1
    st, en = window_plan(U.shape[0], L, None)
    P = np.empty((int(np.sum(en - st)), model.n_outputs))
    if not st.size:
        return P, 0
    z = np.zeros(len(model.submodels), dtype=np.int64)
    clip = simulate_windows(model._SI, model._SF, model._RI, model._RF, model._cf, model._sf, model._wf,
                            np.ascontiguousarray(U), np.ascontiguousarray(np.where(np.isfinite(Y), Y, 0.0)),
                            st, en, L, z, z, P, np.empty((0, 0)))
    return P, int(clip)


def free_run_clip_count(model, recs) -> int:
    """How many free-run predictions over ``recs`` the y clip held (0 = the guard never acted)."""
    return _guard(model, recs)[0]
