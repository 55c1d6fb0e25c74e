"""Compiled kernels of the Hybrid Neuro-Fuzzy Network (HNFN), normalised units.

Everything here is a ``numba.njit(cache=True)`` function on float64 arrays and can be
called from other njit kernels (the AUV identifier and the HNFN controller compose them
instead of writing their own copies). Nothing here knows about scaling: inputs ``x`` are
the *normalised* inputs (about [-1, 1]) and ``yhat`` is the normalised output. The
estimator classes in :mod:`hnfn_auv.hnfn.model` do the scaling.

Model (docs/hnfn.md), N inputs, R rules, M = 4N basis functions
-----------------------------------------------------------
* membership   L_ji = exp(-1/2 (x_i - c_ji)^2 / (sigma_ji^2 + eps))
* firing       F_j  = prod_i L_ji
* consequent   yhat_j = sum_m W[m, j] phi_m(x)
* output       yhat = sum_j F_j yhat_j / S,    S = sum_j F_j
* basis        phi = [1, x1, s1, c1, x2, s2, c2, x1x2, x3, s3, c3, x1x2x3, ...]
               s_i = sin(freq x_i), c_i = cos(freq x_i), freq = pi by default.

The normalised firing strengths Fn_j = F_j / S are computed in the log domain (the
common factor exp(-max log F) cancels), so the output stays defined even when every
F_j underflows far from all rules; ``S`` itself is returned un-normalised.

Array shapes (C-contiguous float64)
-----------------------------------
``x (N,)``, ``c (R, N)`` centres, ``s (R, N)`` widths sigma, ``W (M, R)`` consequent
weights. The ``*_r`` variants take an explicit ``n_rules`` and only use the first
``n_rules`` rows of ``c``/``s`` and columns of ``W``, so capacity arrays can grow in place;
the plain variants use ``n_rules = c.shape[0]``.

Public kernels (all return values are float64 unless stated)
------------------------------------------------------------
``n_basis(n_inputs) -> int``                                    M = 4 N
``expand(x, freq, phi)``                                        fills phi (M,)
``expand_jac(x, freq, phi, dphi)``                              phi (M,), dphi (M, N) = dphi_m/dx_q
``forward(x, c, s, W, eps, freq) -> yhat``
``forward_r(x, c, s, W, n_rules, eps, freq) -> yhat``
``forward_details_r(x, c, s, W, n_rules, eps, freq, phi, L, F, Fn, yj) -> (yhat, S)``
    fills phi (M,), L (R, N) memberships, F (R,) firing, Fn (R,) = F/S, yj (R,) rule outputs.
``forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj) -> (yhat, S)`` the same without L.
``param_gradient(x, c, s, W, eps, freq, gW, gc, gs) -> yhat``
``param_gradient_r(x, c, s, W, n_rules, eps, freq, gW, gc, gs) -> yhat``
    fills gW (M, R) = dyhat/dW, gc (R, N) = dyhat/dc, gs (R, N) = dyhat/dsigma.
``input_gradient(x, c, s, W, eps, freq, gx) -> yhat``           fills gx (N,) = dyhat/dx
``output_gradients_ws(x, c, s, W, n_rules, eps, freq, gW, gx, phi, dphi, L, F, Fn, yj) -> yhat``
    gW (M, R) = dyhat/dW and gx (N,) = dyhat/dx together, on caller-owned workspace.
``guard_scale(gW, gc, gs, n_rules, eta_w, eta_c, eta_s, gain2, margin) -> (kappa, acted)``
    The convergence guard (docs/hnfn.md). One step theta += eta_theta e g P_theta changes the
    output by e g^2 sum_theta eta_theta ||P_theta||^2 =: e * q, so the error contracts only
    if 0 < q < 2. If q > 2 margin (0 < margin < 1) the rates are scaled by
    kappa = 2 margin / q < 1 and ``acted`` is True; otherwise kappa = 1. ``gain2`` is g^2:
    1 for identification (P = dyhat/dtheta), J_p^2 for a controller whose update is
    theta_c += eta e J_p du/dtheta_c (pass du/dtheta_c as gW, gc, gs).
``apply_step(c, s, W, n_rules, gW, gc, gs, step_w, step_c, step_s)``
    theta += step_theta * P_theta in place (step = eta * kappa * e * gain).
``bp_update_r(x, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, guarded, margin)
    -> (yhat_before, acted)``
    One guarded (or, with guarded=False, plain fixed-rate) back-propagation step on one
    sample, E = 1/2 (y - yhat)^2. ``acted`` is 1 when the guard capped the rates.
``bp_update(x, y, c, s, W, eps, freq, eta_w, eta_c, eta_s, guarded, margin)`` same, all rules.

Data-set kernels (one compiled loop over samples and epochs)
------------------------------------------------------------
``predict_batch(X, c, s, W, eps, freq, out)``                  X (n, N) -> out (n,)
``input_gradient_batch(X, c, s, W, eps, freq, out)``           out (n, N)
``structure_batch(X, y, c, s, W, n_rules, max_rules, threshold, sigma_init, eps, freq,
                  init_mode, seed, created_idx, created_ent) -> n_rules``
    Entropy structure generation (the paper's eq. 15-16; docs/hnfn.md) on capacity arrays, most novel sample
    first (monotone in the threshold, order-independent); ``structure_online`` is the
    sample-by-sample form used on-line. Both record the creating sample and its ENT_max.
``bp_epochs(X, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, epochs, guarded,
            margin, shuffle, seed, mse_out) -> guard_count``
``consequent_design(X, c, s, eps, freq, A)``                    A (n, M R): yhat = A vec(W)
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "n_basis",
    "expand",
    "expand_jac",
    "forward",
    "forward_r",
    "forward_details_r",
    "forward_core_r",
    "param_gradient",
    "param_gradient_r",
    "input_gradient",
    "input_gradient_r",
    "guard_scale",
    "apply_step",
    "bp_update",
    "bp_update_r",
    "predict_batch",
    "input_gradient_batch",
    "structure_batch",
    "structure_online",
    "bp_epochs",
    "consequent_design",
    "INIT_RANDOM",
    "INIT_TARGET",
]

INIT_RANDOM = 0  # new rule's consequent weights uniform in [-1, 1] (the paper's choice)
INIT_TARGET = 1  # new rule's consequent = constant equal to the sample's target [choice]


@njit(cache=True)
def n_basis(n_inputs):
    return 4 * n_inputs


@njit(cache=True)
def expand(x, freq, phi):
    """Trigonometric functional-link expansion of x (N,) into phi (4N,)."""
    n = x.shape[0]
    phi[0] = 1.0
    prod = 1.0
    k = 1
    for i in range(n):
        xi = x[i]
        prod *= xi
        phi[k] = xi
        phi[k + 1] = np.sin(freq * xi)
        phi[k + 2] = np.cos(freq * xi)
        k += 3
        if i > 0:
            phi[k] = prod
            k += 1


@njit(cache=True)
def expand_jac(x, freq, phi, dphi):
    """Expansion and its Jacobian dphi[m, q] = d phi_m / d x_q."""
    n = x.shape[0]
    expand(x, freq, phi)
    for m in range(dphi.shape[0]):
        for q in range(n):
            dphi[m, q] = 0.0
    k = 1
    for i in range(n):
        xi = x[i]
        dphi[k, i] = 1.0
        dphi[k + 1, i] = freq * np.cos(freq * xi)
        dphi[k + 2, i] = -freq * np.sin(freq * xi)
        k += 3
        if i > 0:
            # d/dx_q prod_{l<=i} x_l = prod_{l<=i, l!=q} x_l (no division: safe at 0)
            for q in range(i + 1):
                p = 1.0
                for l in range(i + 1):
                    if l != q:
                        p *= x[l]
                dphi[k, q] = p
            k += 1


@njit(cache=True)
def forward_details_r(x, c, s, W, n_rules, eps, freq, phi, L, F, Fn, yj):
    """Forward pass keeping every intermediate, memberships L included; returns (yhat, S)."""
    out = forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj)
    for j in range(n_rules):
        for i in range(x.shape[0]):
            d = x[i] - c[j, i]
            L[j, i] = np.exp(-0.5 * d * d / (s[j, i] * s[j, i] + eps))
    return out


@njit(cache=True)
def forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj):
    """The forward pass of :func:`forward_details_r` without the memberships (the hot paths
    need only phi, F, Fn, yj: this saves R·N exponentials); returns (yhat, S)."""
    n = x.shape[0]
    M = phi.shape[0]
    expand(x, freq, phi)
    lmax = -np.inf
    for j in range(n_rules):
        logf = 0.0
        for i in range(n):
            d = x[i] - c[j, i]
            a = -0.5 * d * d / (s[j, i] * s[j, i] + eps)
            logf += a
        Fn[j] = logf  # temporarily the log firing strength
        if logf > lmax:
            lmax = logf
        acc = 0.0
        for m in range(M):
            acc += W[m, j] * phi[m]
        yj[j] = acc
    S = 0.0
    Sn = 0.0
    for j in range(n_rules):
        F[j] = np.exp(Fn[j])
        S += F[j]
        Fn[j] = np.exp(Fn[j] - lmax)
        Sn += Fn[j]
    yhat = 0.0
    for j in range(n_rules):
        Fn[j] /= Sn
        yhat += Fn[j] * yj[j]
    return yhat, S


@njit(cache=True)
def _alloc(n, n_rules, M):
    phi = np.empty(M)
    L = np.empty((max(n_rules, 1), n))
    F = np.empty(max(n_rules, 1))
    Fn = np.empty(max(n_rules, 1))
    yj = np.empty(max(n_rules, 1))
    return phi, L, F, Fn, yj


@njit(cache=True)
def forward_r(x, c, s, W, n_rules, eps, freq):
    phi, L, F, Fn, yj = _alloc(x.shape[0], n_rules, W.shape[0])
    yhat, S = forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj)
    return yhat


@njit(cache=True)
def forward(x, c, s, W, eps, freq):
    return forward_r(x, c, s, W, c.shape[0], eps, freq)


@njit(cache=True)
def _param_gradient_ws(x, c, s, W, n_rules, eps, freq, gW, gc, gs, phi, L, F, Fn, yj):
    n = x.shape[0]
    M = phi.shape[0]
    yhat, S = forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj)
    for j in range(n_rules):
        fj = Fn[j]
        for m in range(M):
            gW[m, j] = fj * phi[m]
        a = (yj[j] - yhat) * fj
        for i in range(n):
            v = s[j, i] * s[j, i] + eps
            d = x[i] - c[j, i]
            gc[j, i] = a * d / v
            gs[j, i] = a * s[j, i] * d * d / (v * v)
    return yhat


@njit(cache=True)
def param_gradient_r(x, c, s, W, n_rules, eps, freq, gW, gc, gs):
    """dyhat/dW -> gW (M, R), dyhat/dc -> gc (R, N), dyhat/dsigma -> gs (R, N); returns yhat."""
    phi, L, F, Fn, yj = _alloc(x.shape[0], n_rules, W.shape[0])
    return _param_gradient_ws(x, c, s, W, n_rules, eps, freq, gW, gc, gs, phi, L, F, Fn, yj)


@njit(cache=True)
def param_gradient(x, c, s, W, eps, freq, gW, gc, gs):
    return param_gradient_r(x, c, s, W, c.shape[0], eps, freq, gW, gc, gs)


@njit(cache=True)
def _input_gradient_ws(x, c, s, W, n_rules, eps, freq, gx, phi, dphi, L, F, Fn, yj):
    """dyhat/dx -> gx; ``dphi`` is unused scratch kept for the callers' workspace layout (the
    consequent gradient is formed without the Jacobian of the expansion)."""
    n = x.shape[0]
    M = phi.shape[0]
    yhat, S = forward_core_r(x, c, s, W, n_rules, eps, freq, phi, F, Fn, yj)
    # d y_j / d x_q without forming the Jacobian of the expansion (expand_jac is O(N^3)): the
    # x, sin, cos terms of x_q sit at b_q, b_q+1, b_q+2 (b_0 = 1, b_q = 4q), the product
    # P_i = prod_{l<=i} x_l at 4i+3 (i >= 1); sum_i t_i dP_i/dx_q = pre_q G_q with
    # pre_q = prod_{l<q} x_l and G_q = t_q + x_{q+1} G_{q+1} (t_0 = 0), in O(N) per rule.
    G = dphi[0]  # workspace (n,)
    for q in range(n):
        gx[q] = 0.0
    for j in range(n_rules):
        fj = Fn[j]
        dj = yj[j] - yhat
        G[n - 1] = W[4 * (n - 1) + 3, j] if n > 1 else 0.0
        for q in range(n - 2, -1, -1):
            G[q] = (W[4 * q + 3, j] if q > 0 else 0.0) + x[q + 1] * G[q + 1]
        pre = 1.0
        for q in range(n):
            b = 1 if q == 0 else 4 * q
            dyj = W[b, j] + freq * (phi[b + 2] * W[b + 1, j] - phi[b + 1] * W[b + 2, j]) + pre * G[q]
            pre *= x[q]
            gx[q] += fj * (dyj - dj * (x[q] - c[j, q]) / (s[j, q] * s[j, q] + eps))
    return yhat


@njit(cache=True)
def output_gradients_ws(x, c, s, W, n_rules, eps, freq, gW, gx, phi, dphi, L, F, Fn, yj):
    """yhat, dyhat/dW -> gW (M, R) and dyhat/dx -> gx (N,) in one forward pass, on caller-owned
    workspace (phi (M,), dphi (M, N), L (R, N), F, Fn, yj (R,)); what a simulation-error
    gradient through a recursion needs at every step."""
    yhat = _input_gradient_ws(x, c, s, W, n_rules, eps, freq, gx, phi, dphi, L, F, Fn, yj)
    M = phi.shape[0]
    for j in range(n_rules):
        fj = Fn[j]
        for m in range(M):
            gW[m, j] = fj * phi[m]
    return yhat


@njit(cache=True)
def input_gradient_r(x, c, s, W, n_rules, eps, freq, gx):
    """dyhat/dx (normalised units) -> gx (N,); returns yhat."""
    M = W.shape[0]
    phi, L, F, Fn, yj = _alloc(x.shape[0], n_rules, M)
    dphi = np.empty((M, x.shape[0]))
    return _input_gradient_ws(x, c, s, W, n_rules, eps, freq, gx, phi, dphi, L, F, Fn, yj)


@njit(cache=True)
def input_gradient(x, c, s, W, eps, freq, gx):
    return input_gradient_r(x, c, s, W, c.shape[0], eps, freq, gx)


@njit(cache=True)
def guard_scale(gW, gc, gs, n_rules, eta_w, eta_c, eta_s, gain2, margin):
    """Convergence guard: returns (kappa, acted) so that kappa * q <= 2 margin."""
    pw = 0.0
    for m in range(gW.shape[0]):
        for j in range(n_rules):
            pw += gW[m, j] * gW[m, j]
    pc = 0.0
    ps = 0.0
    for j in range(n_rules):
        for i in range(gc.shape[1]):
            pc += gc[j, i] * gc[j, i]
            ps += gs[j, i] * gs[j, i]
    q = gain2 * (eta_w * pw + eta_c * pc + eta_s * ps)
    bound = 2.0 * margin
    if q > bound:
        return bound / q, True
    return 1.0, False


@njit(cache=True)
def apply_step(c, s, W, n_rules, gW, gc, gs, step_w, step_c, step_s):
    """theta += step_theta * P_theta for the first n_rules rules (in place)."""
    for m in range(W.shape[0]):
        for j in range(n_rules):
            W[m, j] += step_w * gW[m, j]
    for j in range(n_rules):
        for i in range(c.shape[1]):
            c[j, i] += step_c * gc[j, i]
            s[j, i] += step_s * gs[j, i]


@njit(cache=True)
def _bp_update_ws(x, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, guarded, margin,
                  gW, gc, gs, phi, L, F, Fn, yj):
    yhat = _param_gradient_ws(x, c, s, W, n_rules, eps, freq, gW, gc, gs, phi, L, F, Fn, yj)
    e = y - yhat
    kappa = 1.0
    acted = False
    if guarded:
        kappa, acted = guard_scale(gW, gc, gs, n_rules, eta_w, eta_c, eta_s, 1.0, margin)
    k = kappa * e
    apply_step(c, s, W, n_rules, gW, gc, gs, k * eta_w, k * eta_c, k * eta_s)
    return yhat, acted


@njit(cache=True)
def bp_update_r(x, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, guarded, margin):
    """One BP step on sample (x, y); returns (yhat before the step, guard acted)."""
    n = x.shape[0]
    M = W.shape[0]
    phi, L, F, Fn, yj = _alloc(n, n_rules, M)
    gW = np.empty((M, W.shape[1]))
    gc = np.empty((c.shape[0], n))
    gs = np.empty((c.shape[0], n))
    return _bp_update_ws(x, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, guarded,
                         margin, gW, gc, gs, phi, L, F, Fn, yj)


@njit(cache=True)
def bp_update(x, y, c, s, W, eps, freq, eta_w, eta_c, eta_s, guarded, margin):
    return bp_update_r(x, y, c, s, W, c.shape[0], eps, freq, eta_w, eta_c, eta_s, guarded, margin)


# --------------------------------------------------------------------------- data sets


@njit(cache=True, nogil=True)  # nogil: fits run on threads (ident.crossval.CV_WORKERS)
def predict_batch(X, c, s, W, eps, freq, out):
    n, N = X.shape
    R = c.shape[0]
    phi, L, F, Fn, yj = _alloc(N, R, W.shape[0])
    for k in range(n):
        yhat, S = forward_core_r(X[k], c, s, W, R, eps, freq, phi, F, Fn, yj)
        out[k] = yhat


@njit(cache=True)
def input_gradient_batch(X, c, s, W, eps, freq, out):
    n, N = X.shape
    R = c.shape[0]
    M = W.shape[0]
    phi, L, F, Fn, yj = _alloc(N, R, M)
    dphi = np.empty((M, N))
    gx = np.empty(N)
    for k in range(n):
        _input_gradient_ws(X[k], c, s, W, R, eps, freq, gx, phi, dphi, L, F, Fn, yj)
        for q in range(N):
            out[k, q] = gx[q]


@njit(cache=True)
def _rule_entropy(x, c, s, j, eps):
    """(ENT_j, F_j) of sample x against rule j."""
    ent = 0.0
    logf = 0.0
    for i in range(x.shape[0]):
        d = x[i] - c[j, i]
        a = -0.5 * d * d / (s[j, i] * s[j, i] + eps)
        mu = np.exp(a)
        ent += mu * (1.0 - mu)
        logf += a
    return ent, np.exp(logf)


@njit(cache=True)
def _add_rule(x, yk, c, s, W, j, sigma_init, init_mode):
    for i in range(x.shape[0]):
        c[j, i] = x[i]
        s[j, i] = sigma_init
    if init_mode == INIT_RANDOM:
        for m in range(W.shape[0]):
            W[m, j] = 2.0 * np.random.random() - 1.0
    else:
        for m in range(W.shape[0]):
            W[m, j] = 0.0
        W[0, j] = yk


@njit(cache=True)
def structure_online(X, y, c, s, W, n_rules, max_rules, threshold, sigma_init, eps, freq,
                     init_mode, seed, created_idx, created_ent):
    """Sequential entropy structure generation (the paper's eq. 15-16; docs/hnfn.md), sample by sample.

    For each sample in order: ENT_j = sum_i L_ji (1 - L_ji), ENT_max = max_j ENT_j; a rule
    is added (centre = sample, widths = sigma_init, consequent by ``init_mode``) when there
    is no rule yet, or when ENT_max <= threshold and max_j F_j < 0.5 (the sample is not
    inside an existing rule: mu (1 - mu) is also 0 at a centre), while n_rules < max_rules.
    For the r-th rule added, created_idx[r] = sample index and created_ent[r] = ENT_max.
    Returns the new rule count.
    """
    n, N = X.shape
    if seed >= 0:
        np.random.seed(seed)
    r = 0
    for k in range(n):
        if n_rules >= max_rules:
            break
        x = X[k]
        add = n_rules == 0
        ent_max = 0.0
        if not add:
            f_max = 0.0
            for j in range(n_rules):
                ent, f = _rule_entropy(x, c, s, j, eps)
                if ent > ent_max:
                    ent_max = ent
                if f > f_max:
                    f_max = f
            add = ent_max <= threshold and f_max < 0.5
        if add:
            _add_rule(x, y[k], c, s, W, n_rules, sigma_init, init_mode)
            n_rules += 1
            created_idx[r] = k
            created_ent[r] = ent_max
            r += 1
    return n_rules


@njit(cache=True, nogil=True)  # nogil: fits run on threads (ident.crossval.CV_WORKERS)
def structure_batch(X, y, c, s, W, n_rules, max_rules, threshold, sigma_init, eps, freq,
                    init_mode, seed, created_idx, created_ent):
    """Entropy structure generation over a whole data set, most novel sample first.

    Same criterion as ``structure_online`` (ENT_max <= threshold and max_j F_j < 0.5), but
    instead of visiting the samples in their order, each step adds the candidate with the
    lowest ENT_max among the samples outside every rule (max_j F_j < 0.5), and stops when
    that lowest ENT_max exceeds the threshold. The sequence of candidates does not depend on
    the threshold, so the rule set for a lower threshold is a prefix of the one for a higher
    threshold: a lower ENT-bar never gives more rules, and the result does not depend on
    the sample order (except for the first rule, sample 0, when there is none yet).
    """
    n, N = X.shape
    if seed >= 0:
        np.random.seed(seed)
    ent_max = np.zeros(n)
    f_max = np.zeros(n)
    for k in range(n):
        for j in range(n_rules):
            ent, f = _rule_entropy(X[k], c, s, j, eps)
            if ent > ent_max[k]:
                ent_max[k] = ent
            if f > f_max[k]:
                f_max[k] = f
    r = 0
    while n_rules < max_rules:
        if n_rules == 0:
            best = 0
            best_ent = 0.0
        else:
            best = -1
            best_ent = np.inf
            for k in range(n):
                if f_max[k] < 0.5 and ent_max[k] < best_ent:
                    best_ent = ent_max[k]
                    best = k
            if best < 0 or best_ent > threshold:
                break
        _add_rule(X[best], y[best], c, s, W, n_rules, sigma_init, init_mode)
        created_idx[r] = best
        created_ent[r] = best_ent
        r += 1
        j = n_rules
        n_rules += 1
        for k in range(n):
            ent, f = _rule_entropy(X[k], c, s, j, eps)
            if ent > ent_max[k]:
                ent_max[k] = ent
            if f > f_max[k]:
                f_max[k] = f
    return n_rules


@njit(cache=True)
def bp_epochs(X, y, c, s, W, n_rules, eps, freq, eta_w, eta_c, eta_s, epochs, guarded,
              margin, shuffle, seed, mse_out):
    """``epochs`` passes of sample-by-sample BP; mse_out[e] = mean squared a-priori error.

    Returns how often the convergence guard acted in total.
    """
    n, N = X.shape
    M = W.shape[0]
    if seed >= 0:
        np.random.seed(seed)
    phi, L, F, Fn, yj = _alloc(N, n_rules, M)
    gW = np.empty((M, W.shape[1]))
    gc = np.empty((c.shape[0], N))
    gs = np.empty((c.shape[0], N))
    order = np.arange(n)
    count = 0
    for ep in range(epochs):
        if shuffle:
            np.random.shuffle(order)
        acc = 0.0
        for kk in range(n):
            k = order[kk]
            yhat, acted = _bp_update_ws(X[k], y[k], c, s, W, n_rules, eps, freq, eta_w, eta_c,
                                        eta_s, guarded, margin, gW, gc, gs, phi, L, F, Fn, yj)
            e = y[k] - yhat
            acc += e * e
            if acted:
                count += 1
        mse_out[ep] = acc / max(n, 1)
    return count


@njit(cache=True, nogil=True)  # nogil: fits run on threads (ident.crossval.CV_WORKERS)
def consequent_design(X, c, s, eps, freq, A):
    """A[k, m * R + j] = Fn_j(x_k) phi_m(x_k), so yhat = A @ W.ravel() (W is (M, R))."""
    n, N = X.shape
    R = c.shape[0]
    M = 4 * N
    Wz = np.zeros((M, R))
    phi, L, F, Fn, yj = _alloc(N, R, M)
    for k in range(n):
        forward_core_r(X[k], c, s, Wz, R, eps, freq, phi, F, Fn, yj)
        for m in range(M):
            for j in range(R):
                A[k, m * R + j] = Fn[j] * phi[m]
