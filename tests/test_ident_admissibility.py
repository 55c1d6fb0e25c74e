"""The admissibility of the blocked cross-validation (``crossval.admissible_errors``): the paired
per-output test over the folds that replaced "within 1 % of ARX in every fold" (2026-12-16)."""

from __future__ import annotations

import numpy as np

from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.crossval import SELECTION_FOLD_CAP, admissible_errors, select_cv
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.identifier import SELECTION_TOLERANCE

REF = np.array([[0.50, 0.40], [0.30, 0.20], [0.45, 0.35], [0.60, 0.25]])  # folds x outputs


def _every_fold(E, R, tol=SELECTION_TOLERANCE):
    """The rule before: within the tolerance in every fold and on every output."""
    return bool(np.all(E <= R * (1 + tol)))


def test_one_noisy_fold_does_not_veto_a_candidate_that_wins_on_average():
    # output 0 wins by 30-40 % in every fold; output 1 better on average, 3.5 % worse in one fold
    E = REF * np.array([[0.62, 0.965], [0.70, 0.97], [0.66, 1.035], [0.64, 0.958]])
    assert not _every_fold(E, REF)
    assert admissible_errors(E, REF)


def test_a_candidate_that_loses_one_output_on_average_is_refused():
    # a large win on output 0, output 1 worse by 1.5-2.5 % in every fold (each fold within 5 %)
    E = REF * np.array([[0.5, 1.02], [0.5, 1.015], [0.5, 1.025], [0.5, 1.02]])
    assert not admissible_errors(E, REF)
    # one fold at 1.03 and exact ties elsewhere: mean 0.74 % but its standard error as large: refused
    E = REF * np.array([[0.5, 1.03], [0.5, 1.0], [0.5, 1.0], [0.5, 1.0]])
    assert not admissible_errors(E, REF)
    # 1.03 once, made up for by the other folds with margin: admitted
    E = REF * np.array([[0.5, 1.03], [0.5, 0.97], [0.5, 0.96], [0.5, 0.97]])
    assert admissible_errors(E, REF)


def test_a_fold_beyond_the_five_percent_bound_is_refused_however_good_the_mean():
    # the blind KVLCC2 pattern: half the error in three folds, 1.84 x in the fourth
    E = REF * np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 1.84]])
    assert not admissible_errors(E, REF)
    E = REF * np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 1.0 + SELECTION_FOLD_CAP + 1e-6]])
    assert not admissible_errors(E, REF)
    E = REF * np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 1.0 + SELECTION_FOLD_CAP - 1e-6]])
    assert admissible_errors(E, REF)
    E = REF.copy()
    E[2, 0] = np.nan  # a diverged free run in one fold
    assert not admissible_errors(E, REF)


def test_the_rule_only_admits_more_than_the_every_fold_rule():
    """Everything within 1 % in every fold stays admissible (so the reference, and the worst case,
    are ARX as before); random fold matrices, 2-6 folds."""
    rng = np.random.default_rng(0)
    n_old = n_new = 0
    for _ in range(2000):
        K = int(rng.integers(2, 7))
        R = rng.uniform(0.1, 1.0, (K, 3))
        E = R * np.exp(rng.normal(-0.02, 0.03, (K, 3)))
        old, new = _every_fold(E, R), admissible_errors(E, R)
        assert new or not old
        n_old += old
        n_new += new
    assert admissible_errors(REF, REF)
    assert n_new > n_old > 0  # the test sees both kinds


def _system(n, seed, noise):
    """Two outputs: a with a |a|a term, b linear in a and d (its error follows a's model)."""
    rng = np.random.default_rng(seed)
    U = np.repeat(rng.uniform(-1, 1, n // 15 + 1), 15)[:n, None]
    Y = np.zeros((n, 2))
    for k in range(n - 1):
        Y[k + 1, 0] = 0.8 * Y[k, 0] + 0.3 * U[k, 0] - 0.4 * Y[k, 0] * abs(Y[k, 0])
        Y[k + 1, 1] = 0.6 * Y[k, 1] + 0.2 * Y[k, 0] + 0.1 * U[k, 0]
    return U, Y + noise * rng.standard_normal(Y.shape)


def _no_residual(m):
    m.hnfn_candidates = []  # the product backbones alone: keeps the test fast
    return m


def test_select_cv_takes_the_candidate_one_fold_would_have_vetoed():
    names = ("a", "b")
    U, Y = _system(600, 1, 0.05)
    make = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n, products=product_pool(names)))  # noqa: E731
    model, tried = select_cv(make, [U[:450]], [Y[:450]], [U[450:]], [Y[450:]], lags=(1,), products=prod)
    ref = np.array(tried["lag 1 [none,none]"]["fold_nrmse"])
    ch = tried[model.selection_["chosen"]]
    E = np.array(ch["fold_nrmse"])
    assert ch["admissible"] and model.selection_["chosen"].startswith("lag 1 products")
    # b is more than 1 % worse than ARX in some fold (the old rule's veto), better on average
    assert np.max(E[:, 1] / ref[:, 1]) > 1.0 + SELECTION_TOLERANCE
    assert np.mean(np.log(E[:, 1] / ref[:, 1])) < 0.0
    # and the best candidate the every-fold rule admits scores clearly worse in CV
    old = min(r["cv_score"] for r in tried.values() if _every_fold(np.array(r["fold_nrmse"]), ref))
    assert ch["cv_score"] < 0.92 * old
    # every admissible row passes the paired test by hand; the refused ones fail it
    for r in tried.values():
        F = np.array(r["fold_nrmse"])
        d = np.log(F / ref) if np.all(np.isfinite(F)) else None
        ok = d is not None and bool(np.all(F <= (1 + SELECTION_FOLD_CAP) * ref + 1e-15) and np.all(
            d.mean(axis=0) + d.std(axis=0, ddof=1) / np.sqrt(len(d)) <= np.log1p(SELECTION_TOLERANCE) + 1e-12))
        assert r["admissible"] == ok
    # on a fresh record of the same system: far better than ARX(1, 1) on a, and better on b too
    Uf, Yf = _system(3000, 9, 0.05)
    arx = ARXModel(1, 1).fit(Y, U)
    e_h = np.sqrt(np.mean((model.predict(Uf, Yf, None, "free_run", n_initial=4)[4:] - Yf[4:]) ** 2, axis=0))
    e_a = np.sqrt(np.mean((arx.simulate(Yf, Uf, "free_run", n_initial=4)[4:] - Yf[4:]) ** 2, axis=0))
    assert e_h[0] < 0.85 * e_a[0] and e_h[1] < 0.97 * e_a[1]
