"""Forward selection of regressors by orthogonal least squares (the error-reduction ratio).

The term selection of a polynomial NARX model (Billings, Chen & Korenberg 1989; Billings,
*Nonlinear System Identification*, Wiley 2013, ch. 3: forward-regression orthogonal least squares,
FROLS): candidate columns are taken one at a time, each the one whose part orthogonal to the
columns already in the model explains most of the target's energy,

    ERR_i = (wᵢᵀ y)² / ((wᵢᵀ wᵢ)(yᵀ y)),   wᵢ = pᵢ − projection of pᵢ on the chosen columns.

Here some columns are *forced* in first (the linear ARX regressors and the intercept of the log
identifier's backbone), so the selected model always contains the linear one and the ERR is the
share of what the linear model leaves that each term explains. The stopping point (how many
terms) is not decided here: :mod:`hnfn_auv.ident.crossval` offers the first 1..``max_terms`` terms
as candidates and its blocked cross-validation chooses (an information criterion on the training
rows would be a second rule beside the one every other choice uses).
"""

from __future__ import annotations

import numpy as np

__all__ = ["forward_select", "product_pool"]


def forward_select(forced: np.ndarray, candidates: np.ndarray, y: np.ndarray, max_terms: int,
                   min_err: float = 1e-6) -> tuple[list[int], list[float]]:
    """Order in which forward orthogonal least squares takes ``candidates``' columns.

    ``forced`` (n, p): columns always in the model (may have 0 columns); ``candidates`` (n, q);
    ``y`` (n,). Returns ``(indices, err)``: up to ``max_terms`` candidate column indices in the
    order taken and the error-reduction ratio of each (its share of the energy of ``y`` left by
    ``forced`` and the terms before it). Stops early when no remaining column has an ERR above
    ``min_err`` (nothing left to explain, or the rest is collinear with what is in)."""
    forced = np.asarray(forced, dtype=float).reshape(len(y), -1)
    P = np.asarray(candidates, dtype=float).reshape(len(y), -1)
    y = np.asarray(y, dtype=float)
    if not (np.all(np.isfinite(forced)) and np.all(np.isfinite(P)) and np.all(np.isfinite(y))):
        raise ValueError("forward_select: non-finite values in the regressors or the target")
    # unit-RMS columns: the ERR is scale-free, this only keeps the projections well conditioned
    def unit(A):
        s = np.sqrt(np.mean(A**2, axis=0)) if A.size else np.ones(A.shape[1])
        s[~(s > 0)] = 1.0
        return A / s

    F, P = unit(forced), unit(P)
    if F.shape[1]:
        Q, _ = np.linalg.qr(F)
        r = y - Q @ (Q.T @ y)
        W = P - Q @ (Q.T @ P)
    else:
        r, W = y.copy(), P.copy()
    yy = float(y @ y)
    if yy <= 0:
        return [], []
    chosen: list[int] = []
    errs: list[float] = []
    norms0 = np.sum(P**2, axis=0)
    for _ in range(min(max_terms, P.shape[1])):
        ww = np.sum(W**2, axis=0)
        # a column whose orthogonal part is (numerically) nothing carries no new direction
        ok = ww > 1e-10 * np.maximum(norms0, 1e-300)
        ok[chosen] = False
        if not ok.any():
            break
        g = W.T @ r
        err = np.where(ok, g**2 / np.where(ok, ww, 1.0) / yy, -np.inf)
        i = int(np.argmax(err))
        if not err[i] > min_err:
            break
        chosen.append(i)
        errs.append(float(err[i]))
        w = W[:, i] / np.sqrt(ww[i])
        r = r - w * (w @ r)
        W = W - np.outer(w, w @ W)
    return chosen, errs


def product_pool(outputs, inputs=()) -> tuple[str, ...]:
    """The candidate nonlinear terms of the log identifier's backbone, all at lag 0: every product
    of two fed-back outputs, squares included (``"u*r"``, ``"v*v"``: Coriolis / centripetal and
    second-order terms), |y|y of each (``"|u|*u"``: quadratic damping), every product of three
    outputs, cubes included (``"y*y*y"``: a cubic restoring force, ``"u*u*r"``), the same degree-2
    terms of the inputs (``"delta*delta"``, ``"|delta|*delta"``) and every output times every input
    (``"u*delta"``). The same pool for every data set; forward selection picks from it per sub-model.
    [choice: degree 3 of the outputs only — C(n+2, 3) terms, 10 for three outputs — and at lag 0
    only: the cube of the current output is the restoring term of a hardening spring discretised;
    lagged copies would multiply the pool by the lag]"""
    from itertools import combinations_with_replacement

    def sq(names):
        names = list(names)
        return tuple(f"{a}*{b}" for i, a in enumerate(names) for b in names[i:]) + tuple(f"|{a}|*{a}" for a in names)

    cubes = tuple("*".join(c) for c in combinations_with_replacement(list(outputs), 3))
    return sq(outputs) + cubes + sq(inputs) + tuple(f"{y}*{u}" for y in outputs for u in inputs)
