"""Compiled kernels of the coupled multi-sub-model identifier (SSPM-fed, docs/identification.md).

A *coupled model* is a set of MISO HNFN sub-models, one per predicted output, whose regressors
are exogenous inputs u(k−lag), fed-back outputs ỹ(k−lag) of any sub-model, or auxiliary states
ã(k) that integrate an output (e.g. pitch angle θ from q). "Fed back" follows the SSPM: the
measurement when one is given, the model's own prediction otherwise. Each sub-model is an HNFN
evaluated by the kernels of :mod:`hnfn_auv.hnfn.kernels` (composed, never copied); this module
only adds the bookkeeping around them so one step of all sub-models is a single compiled call.

Flat layout (all C-contiguous)
------------------------------
``SI (n_sub, 8) int64``   [output index, n_regressors N, n_rules R, increment flag,
                           regressor offset, c/σ offset, W offset, n_hnfn: how many of the first
                           regressors the HNFN reads (its premises); the others (product terms,
                           regressors outside the premises) enter the linear backbone only]
``SF (n_sub, 12) float64`` [eps, freq, y_offset, y_scale, eta_w, eta_c, eta_sigma, x_clip, lin0, y_clip, x_extrap, u_hold]
                          x_clip > 0 limits every normalised regressor of the HNFN to [−x_clip, x_clip],
                          so a model fed its own predictions never evaluates its expansion far outside
                          the domain it was trained on [choice]; beyond it the residual is flat (its
                          value at the clip), or with x_extrap = 1 continued to first order:
                          HNFN(x_c) + ∇HNFN(x_c)·(x − x_c), x_c the clipped regressors (the tangent
                          plane at the edge; the expansion's sin/cos terms are never evaluated outside
                          the range, ``edge_distance``); y_clip > 0 keeps every prediction
                          inside ±y_clip (normalised) of its own fed-back regressor's training range
                          (if it has one), a divergence guard; 0 disables each. u_hold = 1: every
                          input among the HNFN's regressors is held at the edge of its training range
                          (±x_clip of its scaling) before the backbone and the HNFN read it, so beyond
                          the data the model is flat in that input (backbone and residual alike) and
                          its sensitivity to it is 0; u_hold = 0: the backbone continues linearly.
``RI (n_reg, 3) int64``   [kind (0 input, 1 output, 2 auxiliary, 3 product ỹ_a ỹ_b, 4 |ỹ_a| ỹ_b, 5-7 the
                          products with inputs, 8 degree 3 ỹ_a ỹ_b ỹ_c, 9 a function of aux states), index, lag
                          (for 3-7: index a, and b in the lag slot; for 8: a, and b·ny + c in the lag
                          slot; every factor at lag 0; for 9 aux state a, the function's code in the
                          lag slot: ``AUX_SIN`` sin ã_a, ``AUX_COS`` cos ã_a, ``AUX_SIN_COS`` + b
                          sin ã_a cos ã_b, ``AUX_COS_COS`` + b cos ã_a cos ã_b: the restoring terms of
                          Fossen's g(η); like the products 3-7 it enters the backbone only, within
                          its training range)]
``RF (n_reg, 3) float64`` [x_offset, x_scale, lin] (normalised x = (raw − offset) / scale; lin = the
                          coefficient of the raw, unclipped regressor in the linear backbone)

Each sub-model predicts  ŷ(k+1) = b + lin0 + Σ_q lin_q v_q + HNFN(x),  b = ỹ(k) for an increment
model, else 0: a linear ARX backbone on the raw regressors v plus the HNFN on the residual. With
lin = 0 it is the plain HNFN; with a zero HNFN it is exactly the linear model. On-line learning
adapts the HNFN part only.
``cf, sf, wf``            concatenated centres (R·N), widths (R·N) and weights (4N·R, row-major
                          (M, R)) of every sub-model.
With increment = 1 the sub-model predicts y(k+1) − ỹ(k) instead of y(k+1) [choice].

State (``ST``) arrays, owned by the caller and updated in place:
``hy (L, ny)`` ỹ history (row 0 = ỹ(k)), ``hm (L, ny)`` 1.0 where that entry was measured, ``hu (L, nu)`` input history, ``aux (na,)`` ã(k),
``aux_src``: per aux state the output it integrates (ã(k) = ã(k−1) + dt ỹ_src(k−1)); with
``KIN_EULER`` appended, followed by [aux index of φ, of θ, output index of p, q, r], φ and θ are
propagated instead by the Euler-angle kinematics φ̇ = p + (q sin φ + r cos φ) tan θ,
θ̇ = q cos φ − r sin φ (Fossen 2021, eq. 2.29), Heun's rule over [k−1, k] from ỹ(k−1) and ỹ(k),
``xprev (n_sub, Nmax)`` the normalised regressors of the last prediction, ``base (n_sub,)`` the
ỹ(k) the increments were added to, ``bmeas (n_sub,)`` 1.0 if that ỹ(k) was measured, ``pred (ny,)`` ŷ(k+1), ``sens (ny, nu)`` dŷ(k+1)/du(k):
the derivative of exactly what ``pred`` computes (backbone coefficient plus the HNFN's gradient,
zero in a regressor held at its clip, and a zero row where the prediction guard y_clip acts).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hnfn_auv.hnfn.kernels import _bp_update_ws, _input_gradient_ws, forward_core_r

# The flat-buffer kernels (``coupled_step``, ``coupled_run``, ``packed_step``) stay importable for
# composition by other kernels but are not public API: :class:`hnfn_auv.ident.identifier.CoupledIdentifier`
# is the named structure around them.
__all__ = ["KIND_INPUT", "KIND_OUTPUT", "KIND_AUX", "KIND_PRODUCT", "KIND_ABS_PRODUCT", "KIND_UU_PRODUCT", "KIND_ABS_UU_PRODUCT",
           "KIND_YU_PRODUCT", "KIND_TRIPLE", "KIND_AUX_FUNCTION", "SI_COLUMNS", "SF_COLUMNS", "SF_EPS", "SF_FREQ",
           "SF_Y_OFFSET", "SF_Y_SCALE", "SF_X_CLIP", "SF_LIN0", "SF_Y_CLIP", "SF_X_EXTRAP", "SF_U_HOLD", "RF_OFFSET", "RF_SCALE",
           "RF_LIN", "RI_KIND", "RI_IDX", "RI_LAG"]

SI_COLUMNS = 8  # columns of SI (layout above)
SF_COLUMNS = 12  # columns of SF (layout above)
# SF's and RF's columns by name, for the Python code that reads or adapts a packed model in place
(SF_EPS, SF_FREQ, SF_Y_OFFSET, SF_Y_SCALE, SF_ETA_W, SF_ETA_C, SF_ETA_SIGMA, SF_X_CLIP, SF_LIN0, SF_Y_CLIP, SF_X_EXTRAP,
 SF_U_HOLD) = range(SF_COLUMNS)
RF_OFFSET, RF_SCALE, RF_LIN = 0, 1, 2
RI_KIND, RI_IDX, RI_LAG = 0, 1, 2  # RI's columns: the regressor's kind, its signal index, its lag (or 2nd factor)

KIND_INPUT = 0
KIND_OUTPUT = 1
KIND_AUX = 2
KIND_PRODUCT = 3      # ỹ_idx(k) · ỹ_lag(k): a product of two fed-back outputs (the lag slot holds the 2nd index)
KIND_ABS_PRODUCT = 4  # |ỹ_idx(k)| · ỹ_lag(k)
KIND_UU_PRODUCT = 5   # u_idx(k) · u_lag(k): a product of two inputs at lag 0
KIND_ABS_UU_PRODUCT = 6  # |u_idx(k)| · u_lag(k)
KIND_YU_PRODUCT = 7   # ỹ_idx(k) · u_lag(k): a fed-back output times an input
# ỹ_a(k) ỹ_b(k) ỹ_c(k), a = idx, b = lag // ny, c = lag % ny: a degree-3 product of fed-back outputs
# (the cube ỹ_a³ when a = b = c). Not clipped to its training range, unlike the kinds 3-7 [choice: a
# cubic restoring force is the term that must extrapolate (a hardening spring beyond the estimation
# amplitude); its factors are fed-back outputs, which the prediction guard y_clip bounds]
KIND_TRIPLE = 8
KIND_AUX_FUNCTION = 9  # a function of aux states (code in the lag slot): the restoring terms of Fossen's g(η)
AUX_SIN = 1
AUX_COS = 2
AUX_SIN_COS = 16      # + b: sin ã_idx cos ã_b
AUX_COS_COS = 32      # + b: cos ã_idx cos ã_b
KIN_EULER = 1         # aux_src[n_aux]: φ, θ by the Euler-angle kinematics (module docstring)
TAN_THETA_MAX = 11.43  # |tan θ| in the kinematics held below tan 85° (a prediction near ±90° pitch stays finite)


@njit(cache=True)
def sub_hnfn(SI, cf, sf, wf, j, N):
    """Views of sub-model j's residual HNFN in the packed arrays: centres c and widths s (R, N),
    consequents W (4N, R) (N = the regressors its HNFN reads)."""
    R = SI[j, 2]
    co = SI[j, 5]
    wo = SI[j, 6]
    return (cf[co:co + R * N].reshape((R, N)), sf[co:co + R * N].reshape((R, N)),
            wf[wo:wo + 4 * N * R].reshape((4 * N, R)))


@njit(cache=True)
def sub_regressors(SI, SF, RI, RF, j, hy, hu, aux, x, inside, raw):
    """The regressors of sub-model j from the histories: returns (lin, N), the backbone's part
    of the prediction (intercept + coefficients · regressors; product terms clipped to their
    training range) and the number N of regressors its HNFN reads; fills raw[:n] with the n
    regressor values the backbone reads, x[:N] with the first N normalised and clipped to
    ±x_clip and inside[:N] with 1.0 where x_q is inside that range (0.0 where it was clipped:
    the HNFN is flat in it there). One implementation for the identifier's step
    (:func:`coupled_step`), its parameter Jacobian and the simulation-error training
    (``ident.simerror``). The regressor kinds are switched on in this loop, not in a helper
    called per regressor: a compiled call taking the three history arrays cost about 45 ns per
    regressor (216 per step of the six ARX(4) sub-models: half the step's time)."""
    N_all = SI[j, 1]
    ro = SI[j, 4]
    N = SI[j, 7]
    lin = SF[j, 8]
    lim = SF[j, 7]
    for q in range(N_all):
        kind = RI[ro + q, 0]
        idx = RI[ro + q, 1]
        lag = RI[ro + q, 2]
        if kind == KIND_INPUT:
            v = hu[lag, idx]
        elif kind == KIND_OUTPUT:
            v = hy[lag, idx]
        elif kind == KIND_PRODUCT:
            v = hy[0, idx] * hy[0, lag]
        elif kind == KIND_ABS_PRODUCT:
            v = abs(hy[0, idx]) * hy[0, lag]
        elif kind == KIND_UU_PRODUCT:
            v = hu[0, idx] * hu[0, lag]
        elif kind == KIND_ABS_UU_PRODUCT:
            v = abs(hu[0, idx]) * hu[0, lag]
        elif kind == KIND_YU_PRODUCT:
            v = hy[0, idx] * hu[0, lag]
        elif kind == KIND_TRIPLE:
            ny = hy.shape[1]
            v = hy[0, idx] * hy[0, lag // ny] * hy[0, lag % ny]
        elif kind == KIND_AUX:
            v = aux[idx]
        elif lag == AUX_SIN:
            v = np.sin(aux[idx])
        elif lag == AUX_COS:
            v = np.cos(aux[idx])
        elif lag >= AUX_COS_COS:
            v = np.cos(aux[idx]) * np.cos(aux[lag - AUX_COS_COS])
        else:
            v = np.sin(aux[idx]) * np.cos(aux[lag - AUX_SIN_COS])
        held = False
        if lim > 0.0 and ((kind >= KIND_PRODUCT and kind != KIND_TRIPLE)
                          or (kind == KIND_INPUT and q < N and SF[j, 11] != 0.0)):
            # a product term enters the backbone only within its training range (clipped like
            # the HNFN's regressors): outside the data a quadratic term is not extrapolated;
            # u_hold: an input among the HNFN's regressors is held at the edge of its training
            # range the same way (flat beyond the data, ``held``)
            vhi = RF[ro + q, 0] + lim * RF[ro + q, 1]
            vlo = RF[ro + q, 0] - lim * RF[ro + q, 1]
            if v > vhi:
                v = vhi
                held = kind == KIND_INPUT
            elif v < vlo:
                v = vlo
                held = kind == KIND_INPUT
        raw[q] = v
        lin += RF[ro + q, 2] * v
        if q >= N:
            continue
        xq = (v - RF[ro + q, 0]) / RF[ro + q, 1]
        inside[q] = 0.0 if held else 1.0
        if lim > 0.0:
            if xq > lim:
                xq = lim
                inside[q] = 0.0
            elif xq < -lim:
                xq = -lim
                inside[q] = 0.0
        x[q] = xq
    return lin, N


@njit(cache=True)
def _product_sensitivity(kind, a, b, coef, used, hy, hu, out):
    """Add d(coef · term)/du(k) of a product term with an input to ``out`` (nu,); nothing where the
    term was clipped to its training range (``used`` differs from the unclipped value)."""
    if kind == KIND_UU_PRODUCT:
        if used != hu[0, a] * hu[0, b]:
            return
        out[a] += coef * hu[0, b]
        out[b] += coef * hu[0, a]
    elif kind == KIND_ABS_UU_PRODUCT:
        if used != abs(hu[0, a]) * hu[0, b]:
            return
        out[a] += coef * np.sign(hu[0, a]) * hu[0, b]
        out[b] += coef * abs(hu[0, a])
    else:
        if used != hy[0, a] * hu[0, b]:
            return
        out[b] += coef * hy[0, a]


@njit(cache=True)
def product_output_derivative(kind, a, b, o, used, hy, hu):
    """d(term)/dỹ_o(k) of a product term (kinds 3-8): the derivative of the value the backbone
    reads, ``used``, with respect to the fed-back output o at lag 0; 0.0 where the term was
    clipped to its training range (``used`` differs from the unclipped value) or does not
    contain ỹ_o (a product of inputs)."""
    if kind == KIND_PRODUCT:
        if used != hy[0, a] * hy[0, b]:
            return 0.0
        return (hy[0, b] if a == o else 0.0) + (hy[0, a] if b == o else 0.0)
    if kind == KIND_ABS_PRODUCT:
        if used != abs(hy[0, a]) * hy[0, b]:
            return 0.0
        return (np.sign(hy[0, a]) * hy[0, b] if a == o else 0.0) + (abs(hy[0, a]) if b == o else 0.0)
    if kind == KIND_YU_PRODUCT:
        if a != o or used != hy[0, a] * hu[0, b]:
            return 0.0
        return hu[0, b]
    if kind == KIND_TRIPLE:
        ny = hy.shape[1]
        f0, f1, f2 = hy[0, a], hy[0, b // ny], hy[0, b % ny]
        return (f1 * f2 if a == o else 0.0) + (f0 * f2 if b // ny == o else 0.0) + (f0 * f1 if b % ny == o else 0.0)
    return 0.0


@njit(cache=True)
def clip_prediction(SI, SF, RI, RF, j, p):
    """The prediction guard of sub-model j: ``p`` held inside ±y_clip of its own fed-back
    regressor's training range; returns (p, whether it acted)."""
    lim = SF[j, 9]
    if lim > 0.0:
        o = SI[j, 0]
        ro = SI[j, 4]
        for q in range(SI[j, 1]):
            if RI[ro + q, 0] == 1 and RI[ro + q, 1] == o and RI[ro + q, 2] == 0:
                hi = RF[ro + q, 0] + lim * RF[ro + q, 1]
                lo = RF[ro + q, 0] - lim * RF[ro + q, 1]
                if p > hi:
                    return hi, True
                if p < lo:
                    return lo, True
                break
    return p, False


@njit(cache=True)
def edge_distance(SF, RF, j, ro, N, x, raw, inside, d):
    """The first-order continuation of sub-model j's residual beyond its clip range: d[:N] = how
    far (normalised) each HNFN regressor lies beyond ±x_clip (x_raw − x_c; 0 inside). Returns
    whether the continuation acts (SF[j, 10] set, the model clips, and some regressor is beyond)."""
    if SF[j, 10] == 0.0 or SF[j, 7] <= 0.0:
        return False
    beyond = False
    for q in range(N):
        d[q] = 0.0
        if inside[q] == 0.0:
            d[q] = (raw[q] - RF[ro + q, 0]) / RF[ro + q, 1] - x[q]
            beyond = True
    return beyond


@njit(cache=True)
def edge_curvature(x, c, s, W, R, eps, freq, d, N, xs, gp, gm, phi, dphi, L, F, Fn, yj, hd):
    """hd[:N] = Σ_i d_i ∂²HNFN/∂x_i∂x_q at x (the clipped regressors), by a central difference of
    the analytic input gradient along d (step 1e-4 / max|d|; truncation O(step²)): the part of
    the continuation's input derivative that comes from the regressors inside the range."""
    dm = 0.0
    for q in range(N):
        dm = max(dm, abs(d[q]))
    if dm == 0.0:
        for q in range(N):
            hd[q] = 0.0
        return
    t = 1e-4 / dm
    for q in range(N):
        xs[q] = x[q] + t * d[q]
    _input_gradient_ws(xs[:N], c, s, W, R, eps, freq, gp[:N], phi, dphi, L, F, Fn, yj)
    for q in range(N):
        xs[q] = x[q] - t * d[q]
    _input_gradient_ws(xs[:N], c, s, W, R, eps, freq, gm[:N], phi, dphi, L, F, Fn, yj)
    for q in range(N):
        hd[q] = (gp[q] - gm[q]) / (2.0 * t)


@njit(cache=True)
def euler_rates(phi, theta, p, q, r):
    """(φ̇, θ̇) of the Euler-angle kinematics (tan θ held within ±``TAN_THETA_MAX``)."""
    t = np.tan(theta)
    if t > TAN_THETA_MAX:
        t = TAN_THETA_MAX
    elif t < -TAN_THETA_MAX:
        t = -TAN_THETA_MAX
    sp = np.sin(phi)
    cp = np.cos(phi)
    return p + (q * sp + r * cp) * t, q * cp - r * sp


@njit(cache=True)
def propagate_euler(aux, aux_src, dt, hy):
    """φ, θ from ã(k−1) to ã(k) by Heun's rule on the Euler kinematics with the rates ỹ(k−1)
    (row 1 of the shifted history) and ỹ(k) (row 0); the layout of ``aux_src`` in the docstring."""
    na = aux.shape[0]
    ia = aux_src[na + 1]
    it = aux_src[na + 2]
    ip = aux_src[na + 3]
    iq = aux_src[na + 4]
    ir = aux_src[na + 5]
    r1 = 1 if hy.shape[0] > 1 else 0
    f0, g0 = euler_rates(aux[ia], aux[it], hy[r1, ip], hy[r1, iq], hy[r1, ir])
    ph = aux[ia] + dt * f0
    th = aux[it] + dt * g0
    f1, g1 = euler_rates(ph, th, hy[0, ip], hy[0, iq], hy[0, ir])
    aux[ia] = aux[ia] + 0.5 * dt * (f0 + f1)
    aux[it] = aux[it] + 0.5 * dt * (g0 + g1)


@njit(cache=True)
def workspace_size(SI, Nmax):
    """Length of the flat workspace :func:`coupled_step` needs (``Nmax`` = the widest sub-model)."""
    Rmax = 1
    for j in range(SI.shape[0]):
        if SI[j, 2] > Rmax:
            Rmax = SI[j, 2]
    return 13 * Nmax + 7 * Nmax * Rmax + 3 * Rmax


@njit(cache=True)
def coupled_step(SI, SF, RI, RF, cf, sf, wf, aux_src, dt, hy, hm, hu, aux, xprev, base, bmeas, pred, sens,
                 u_k, y_fb, y_learn, a_fb, has_prev, adapt, guarded, margin, want_sens, pairs_only, wsp):
    """One sample of the coupled model.

    1. learn (if ``adapt`` and a previous prediction exists): every sub-model whose output has a
       finite ``y_learn`` takes one guarded BP step on (its last regressors, that target); with
       ``pairs_only`` only if its own output ỹ(k−1) was a measurement too (``bmeas``), so the
       error it learns from is a genuine one-step error and not the drift accumulated between
       sparse measurements [choice];
    2. feed back: ỹ(k) = ``y_fb`` where finite, else the last prediction; ã(k) = ``a_fb`` where
       finite, else ã(k−1) + dt·ỹ_src(k−1). When a measurement arrives, the older history
       entries of that output that were predictions are shifted by the same correction
       (measurement − prediction), so lagged regressors see a consistent signal instead of a
       jump between a predicted ỹ(k−1) and a measured ỹ(k) [choice];
    3. predict ŷ(k+1) into ``pred`` from u(k) = ``u_k`` and the histories (and, if
       ``want_sens``, dŷ(k+1)/du(k) into ``sens`` in the units of the raw data).
    ``wsp``: workspace of at least ``workspace_size(SI, xprev.shape[1])`` (allocated once by the caller).
    Returns the number of guarded updates whose rate the convergence guard capped.
    """
    n_sub = SI.shape[0]
    ny = hy.shape[1]
    nu = hu.shape[1]
    L = hy.shape[0]
    acted_count = 0
    # workspace shared by the sub-models (slices of the caller's flat buffer, reshaped to each one's size)
    Nmax = xprev.shape[1]
    Rmax = 1
    for j in range(n_sub):
        if SI[j, 2] > Rmax:
            Rmax = SI[j, 2]
    o = 0
    phi_w = wsp[o:o + 4 * Nmax]
    o += 4 * Nmax
    L_w = wsp[o:o + Rmax * Nmax]
    o += Rmax * Nmax
    F_w = wsp[o:o + Rmax]
    o += Rmax
    Fn_w = wsp[o:o + Rmax]
    o += Rmax
    yj_w = wsp[o:o + Rmax]
    o += Rmax
    x_w = wsp[o:o + Nmax]
    o += Nmax
    gx_w = wsp[o:o + Nmax]
    o += Nmax
    gW_w = wsp[o:o + 4 * Nmax * Rmax]
    o += 4 * Nmax * Rmax
    gc_w = wsp[o:o + Rmax * Nmax]
    o += Rmax * Nmax
    gs_w = wsp[o:o + Rmax * Nmax]
    o += Rmax * Nmax
    inside_w = wsp[o:o + Nmax]  # 1.0 where the regressor is inside the clip range (else the HNFN is flat in it)
    o += Nmax
    raw_w = wsp[o:o + Nmax]
    o += Nmax
    # the continuation beyond the clip range: distances, curvature term, scratch (``edge_curvature``)
    ext_w = wsp[o:o + 5 * Nmax].reshape((5, Nmax))
    d_w, hd_w, xs_w, gp_w, gm_w = ext_w[0], ext_w[1], ext_w[2], ext_w[3], ext_w[4]
    if adapt and has_prev:
        for j in range(n_sub):
            o = SI[j, 0]
            yt = y_learn[o]
            if not np.isfinite(yt):
                continue
            if pairs_only and bmeas[j] == 0.0:
                continue
            N = SI[j, 7]
            R = SI[j, 2]
            M = 4 * N
            c, s, W = sub_hnfn(SI, cf, sf, wf, j, N)
            target = yt - base[j]
            tn = (target - SF[j, 2]) / SF[j, 3]
            yh, acted = _bp_update_ws(xprev[j, :N], tn, c, s, W, R, SF[j, 0], SF[j, 1], SF[j, 4], SF[j, 5], SF[j, 6],
                                      guarded, margin, gW_w[:M * R].reshape((M, R)), gc_w[:R * N].reshape((R, N)),
                                      gs_w[:R * N].reshape((R, N)), phi_w[:M], L_w[:R * N].reshape((R, N)), F_w[:R],
                                      Fn_w[:R], yj_w[:R])
            if acted:
                acted_count += 1
    # auxiliary states integrate ỹ(k-1) (row 0 of hy before the shift); with the Euler kinematics
    # they are propagated after the shift, from ỹ(k−1) and ỹ(k)
    euler = aux_src.shape[0] > aux.shape[0] and aux_src[aux.shape[0]] == KIN_EULER
    if not euler:
        for a in range(aux.shape[0]):
            if np.isfinite(a_fb[a]):
                aux[a] = a_fb[a]
            else:
                aux[a] = aux[a] + dt * hy[0, aux_src[a]]
    for l in range(L - 1, 0, -1):
        for i in range(ny):
            hy[l, i] = hy[l - 1, i]
            hm[l, i] = hm[l - 1, i]
        for i in range(nu):
            hu[l, i] = hu[l - 1, i]
    for i in range(ny):
        if np.isfinite(y_fb[i]):
            d = y_fb[i] - pred[i]
            hy[0, i] = y_fb[i]
            hm[0, i] = 1.0
            if has_prev:
                for l in range(1, L):
                    if hm[l, i] == 0.0:
                        hy[l, i] += d
        else:
            hy[0, i] = pred[i]
            hm[0, i] = 0.0
    for i in range(nu):
        hu[0, i] = u_k[i]
    if euler:  # from ã(k−1) and the rates at k−1 and k; a measured ã(k) replaces its propagation
        measured = True
        for a in range(aux.shape[0]):
            if not np.isfinite(a_fb[a]):
                measured = False
        if not measured:
            propagate_euler(aux, aux_src, dt, hy)
        for a in range(aux.shape[0]):
            if np.isfinite(a_fb[a]):
                aux[a] = a_fb[a]
    for i in range(ny):
        for q in range(nu):
            sens[i, q] = 0.0
    for j in range(n_sub):
        o = SI[j, 0]
        N_all = SI[j, 1]
        R = SI[j, 2]
        ro = SI[j, 4]
        wo = SI[j, 6]
        lin, N = sub_regressors(SI, SF, RI, RF, j, hy, hu, aux, x_w, inside_w, raw_w)  # the HNFN reads the first N
        M = 4 * N
        c, s, W = sub_hnfn(SI, cf, sf, wf, j, N)
        x = x_w[:N]
        inside = inside_w[:N]
        for q in range(N):
            xprev[j, q] = x[q]
        direct = False  # does an input at lag 0 enter this sub-model's HNFN? (else its HNFN's sensitivity is 0)
        if want_sens:
            for q in range(N_all):  # the backbone's part: the coefficient of each input at lag 0
                if RI[ro + q, 0] == 0 and RI[ro + q, 2] == 0:
                    if raw_w[q] == hu[0, RI[ro + q, 1]]:  # (an input held at its range, u_hold, does not move it)
                        sens[o, RI[ro + q, 1]] += RF[ro + q, 2]
                    if q < N:
                        direct = True
                elif KIND_UU_PRODUCT <= RI[ro + q, 0] <= KIND_YU_PRODUCT and RF[ro + q, 2] != 0.0:
                    _product_sensitivity(RI[ro + q, 0], RI[ro + q, 1], RI[ro + q, 2], RF[ro + q, 2], raw_w[q], hy, hu, sens[o])
        nonzero = False  # a residual HNFN with all-zero consequents outputs exactly 0 (gradient 0): skip it
        for m in range(wo, wo + M * R):
            if wf[m] != 0.0:
                nonzero = True
                break
        ext = nonzero and edge_distance(SF, RF, j, ro, N, x, raw_w, inside, d_w)
        if not nonzero:
            yn = 0.0
        elif direct or ext:
            gx = gx_w[:N]
            yn = _input_gradient_ws(x, c, s, W, R, SF[j, 0], SF[j, 1], gx, phi_w[:M], gc_w[:N].reshape((1, N)),
                                    L_w[:R * N].reshape((R, N)), F_w[:R], Fn_w[:R], yj_w[:R])
            if ext:  # the tangent plane at the edge: HNFN(x_c) + ∇HNFN(x_c)·(x − x_c)
                for q in range(N):
                    yn += gx[q] * d_w[q]
            if direct:
                if ext:  # d/dx_q of the tangent plane: ∇HNFN(x_c)_q, plus Σ_i d_i ∂²HNFN/∂x_i∂x_q for q inside
                    edge_curvature(x, c, s, W, R, SF[j, 0], SF[j, 1], d_w, N, xs_w, gp_w, gm_w, phi_w[:M],
                                   gc_w[:N].reshape((1, N)), L_w[:R * N].reshape((R, N)), F_w[:R], Fn_w[:R], yj_w[:R], hd_w)
                for q in range(N):
                    if RI[ro + q, 0] == 0 and RI[ro + q, 2] == 0 and raw_w[q] == hu[0, RI[ro + q, 1]]:
                        dq = gx[q] + inside[q] * hd_w[q] if ext else inside[q] * gx[q]
                        sens[o, RI[ro + q, 1]] += SF[j, 3] * dq / RF[ro + q, 1]
        else:
            yn, S_ = forward_core_r(x, c, s, W, R, SF[j, 0], SF[j, 1], phi_w[:M], F_w[:R], Fn_w[:R], yj_w[:R])
        b = hy[0, o] if SI[j, 3] == 1 else 0.0
        base[j] = b + lin
        bmeas[j] = hm[0, o]
        p = b + lin + SF[j, 2] + SF[j, 3] * yn
        # keep the prediction inside the clip range of its own fed-back regressor
        p, held = clip_prediction(SI, SF, RI, RF, j, p)
        if held and want_sens:  # a clipped prediction does not move with the inputs
            for i in range(nu):
                sens[o, i] = 0.0
        pred[o] = p
    return acted_count


@njit(cache=True, nogil=True)  # nogil: the cross-validation runs folds on threads (crossval.CV_WORKERS)
def coupled_run(SI, SF, RI, RF, cf, sf, wf, aux_src, dt, hy, hm, hu, aux, xprev, base, bmeas, pred, sens,
                U, Yfb, Ylearn, Afb, adapt, guarded, margin, Yhat, k_start, pairs_only):
    """Run :func:`coupled_step` over a record from sample ``k_start``.

    ``Yhat[k+1]`` receives the prediction made at step k (rows up to ``k_start`` are NaN).
    ``Yfb``/``Afb`` hold the values that may be fed back (NaN elsewhere), ``Ylearn`` the
    targets that may be learnt from. The state arrays must have been reset to ỹ(k_start) etc.
    Returns the guard count.
    """
    n = U.shape[0]
    ny = Yhat.shape[1]
    for k in range(n):
        for i in range(ny):
            Yhat[k, i] = np.nan
    count = 0
    wsp = np.empty(workspace_size(SI, xprev.shape[1]))
    for k in range(k_start, n):
        count += coupled_step(SI, SF, RI, RF, cf, sf, wf, aux_src, dt, hy, hm, hu, aux, xprev, base,
                              bmeas, pred, sens, U[k], Yfb[k], Ylearn[k], Afb[k], k > k_start, adapt,
                              guarded, margin, False, pairs_only, wsp)
        if k + 1 < n:
            for i in range(ny):
                Yhat[k + 1, i] = pred[i]
    return count


# ------------------------------------------------------------------ packed single-call step
# Calling a compiled function from Python costs about 0.4 µs per argument; the on-line
# identifier therefore keeps every array inside three flat buffers and calls ``packed_step``
# with a handful of arguments. The buffers' layout is written by
# :meth:`hnfn_auv.ident.identifier.OnlineIdentifier._pack` into the header of ``IB``:
# IB[0:16] = [n_sub, n_reg, n_aux, L, ny, nu, Nmax, off_SI, off_RI, off_aux_src,
#             off_SF, off_RF, off_cf, off_sf, off_wf, len_cf] (offsets into IB / PB; aux_src is
#             the rest of IB, its kinematics part included),
# len_wf = len(PB) - off_wf; the state buffer SB holds hy, hm, hu, aux, xprev, base, bmeas,
# pred, sens in that order.


@njit(cache=True)
def packed_step(IB, PB, SB, u_k, y_meas, a_meas, flags, margin, dt):
    """One on-line step from the packed buffers; flags = [has_prev, adapt, guarded, want_sens,
    pairs_only]. Returns the guard count of this step."""
    n_sub = IB[0]
    n_reg = IB[1]
    n_aux = IB[2]
    L = IB[3]
    ny = IB[4]
    nu = IB[5]
    Nmax = IB[6]
    SI = IB[IB[7]:IB[7] + SI_COLUMNS * n_sub].reshape((n_sub, SI_COLUMNS))
    RI = IB[IB[8]:IB[8] + 3 * n_reg].reshape((n_reg, 3))
    aux_src = IB[IB[9]:]
    SF = PB[IB[10]:IB[10] + SF_COLUMNS * n_sub].reshape((n_sub, SF_COLUMNS))
    RF = PB[IB[11]:IB[11] + 3 * n_reg].reshape((n_reg, 3))
    cf = PB[IB[12]:IB[12] + IB[15]]
    sf = PB[IB[13]:IB[13] + IB[15]]
    wf = PB[IB[14]:]
    o = 0
    hy = SB[o:o + L * ny].reshape((L, ny))
    o += L * ny
    hm = SB[o:o + L * ny].reshape((L, ny))
    o += L * ny
    hu = SB[o:o + L * nu].reshape((L, nu))
    o += L * nu
    aux = SB[o:o + n_aux]
    o += n_aux
    xprev = SB[o:o + n_sub * Nmax].reshape((n_sub, Nmax))
    o += n_sub * Nmax
    base = SB[o:o + n_sub]
    o += n_sub
    bmeas = SB[o:o + n_sub]
    o += n_sub
    pred = SB[o:o + ny]
    o += ny
    sens = SB[o:o + ny * nu].reshape((ny, nu))
    return coupled_step(SI, SF, RI, RF, cf, sf, wf, aux_src, dt, hy, hm, hu, aux, xprev, base, bmeas, pred, sens,
                        u_k, y_meas, y_meas, a_meas, flags[0] == 1, flags[1] == 1, flags[2] == 1, margin,
                        flags[3] == 1, flags[4] == 1, np.empty(workspace_size(SI, Nmax)))


@njit(cache=True)
def packed_rollout(IB, PB, SB0, SBw, flags0, flags1, margin, dt, tau, y0, a0, off_pred, off_sens, pred, sens):
    """Free-run the packed coupled model from a copy of state ``SB0`` (``SB0`` untouched): the
    first sample feeds the measurement ``y0``/``a0`` (NaN = not measured) with the flags
    ``flags0`` (no adaptation, sensitivity wanted); the rest feed nothing back (``flags1``).
    ``tau`` (H, nu); fills ``pred`` (H, ny) = ŷ(k+1..k+H) and ``sens`` = dŷ(k+1)/du(k)."""
    for i in range(SB0.shape[0]):
        SBw[i] = SB0[i]
    H = tau.shape[0]
    ny = pred.shape[1]
    nu = tau.shape[1]
    nan_y = np.full(ny, np.nan)
    nan_a = np.full(a0.shape[0], np.nan)
    for j in range(H):
        if j == 0:
            packed_step(IB, PB, SBw, tau[0], y0, a0, flags0, margin, dt)
            for o in range(ny):
                for i in range(nu):
                    sens[o, i] = SBw[off_sens + o * nu + i]
        else:
            packed_step(IB, PB, SBw, tau[j], nan_y, nan_a, flags1, margin, dt)
        for o in range(ny):
            pred[j, o] = SBw[off_pred + o]


@njit(cache=True)
def packed_responses(IB, PB, SB0, SBw, flags0, flags1, margin, dt, tau, y0, a0, off_pred, off_sens, h, held, which, pred, sens,
                     G, pred_p, tau_p):
    """Nominal rollout plus the response to each input i with ``which[i]`` (the other columns of
    ``G`` are left as they are): with ``held`` False, G[j, :, i] = ∂ŷ(k+j+1)/∂u_i(k) (an impulse
    at the first sample), else the response to u_i changed over the whole horizon. With ``held``
    False G[0] is the analytic sensitivity (also in ``sens``; with ``held`` True ``sens`` is not
    computed); the other rows are one-sided directional derivatives of the rollout with step h_i."""
    # the analytic sensitivity only where it is used (the nominal rollout's first row, impulse
    # responses); the perturbed rollouts need their predictions only
    flags_p = flags0.copy()
    flags_p[3] = 0
    packed_rollout(IB, PB, SB0, SBw, flags_p if held else flags0, flags1, margin, dt, tau, y0, a0, off_pred, off_sens, pred, sens)
    H = tau.shape[0]
    ny = pred.shape[1]
    nu = tau.shape[1]
    sdummy = np.empty((ny, nu))
    for i in range(nu):
        if not which[i]:
            continue
        for j in range(H):
            for q in range(nu):
                tau_p[j, q] = tau[j, q]
        if held:
            for j in range(H):
                tau_p[j, i] += h[i]
        else:
            tau_p[0, i] += h[i]
        packed_rollout(IB, PB, SB0, SBw, flags_p, flags1, margin, dt, tau_p, y0, a0, off_pred, off_sens, pred_p, sdummy)
        for j in range(H):
            for o in range(ny):
                G[j, o, i] = (pred_p[j, o] - pred[j, o]) / h[i]
    if not held:
        for o in range(ny):
            for i in range(nu):
                G[0, o, i] = sens[o, i]  # every column: the analytic sensitivity costs nothing extra
