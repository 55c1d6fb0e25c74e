"""``HNFNRegressor.ridge_path`` and ``identifier.fit_candidates``: the residual candidates that differ
only in their ridge share one structure and one Gram matrix, and are the same models as fitted one by one."""

from __future__ import annotations

import numpy as np
import pytest

from hnfn_auv.hnfn import HNFNRegressor
from hnfn_auv.ident.identifier import RESIDUAL_CANDIDATES
from hnfn_auv.ident.identifier import fit_candidates


def _data(n=600, N=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, N))
    return X, np.sin(2 * X[:, 0]) * X[:, 1] + 0.3 * X[:, 2] ** 2 + 0.01 * rng.standard_normal(n)


def _same(a, b, mse=True):
    for k in ("centers_", "sigmas_", "weights_", "x_offset_", "x_scale_"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.ridge == b.ridge and (a.y_offset_, a.y_scale_) == (b.y_offset_, b.y_scale_)
    if mse:
        assert a.best_train_mse_ == b.best_train_mse_


def test_ridge_path_equals_fits_one_by_one():
    X, y = _data()
    base = HNFNRegressor(entropy_threshold=0.1, sigma_init=0.2, epochs=0, ridge=1e-3, max_rules=5, de=None).fit(X, y)
    assert base.n_rules_ > 1
    path = base.ridge_path(X, y, [1e-2, 1e-1, 10.0])
    for m, r in zip(path, (1e-2, 1e-1, 10.0)):
        _same(m, HNFNRegressor(**{**base.get_params(), "ridge": r}).fit(X, y))
    # a stronger ridge shrinks the consequents, and the base model is left as it was
    assert np.linalg.norm(path[-1].weights_) < np.linalg.norm(path[0].weights_)
    _same(base, HNFNRegressor(**base.get_params()).fit(X, y))
    np.testing.assert_array_equal(path[1].predict(X), HNFNRegressor(**{**base.get_params(), "ridge": 1e-1}).fit(X, y).predict(X))


def test_ridge_path_only_for_least_squares_fits():
    X, y = _data(200)
    m = HNFNRegressor(epochs=2, de=None).fit(X, y)
    with pytest.raises(ValueError, match="epochs 0"):
        m.ridge_path(X, y, [1e-2])


def test_fit_candidates_equals_fits_one_by_one():
    X, y = _data(500, 6, seed=1)
    kw = {"max_rules": 5, "epochs": 30, "de": {"pop_size": 10}, "random_state": 0}
    cands = list(RESIDUAL_CANDIDATES) + [{"entropy_threshold": 0.1, "sigma_init": 0.4, "epochs": 1, "ridge": 1e-2}]
    got = fit_candidates(kw, cands, X, y)
    for m, c in zip(got, cands):
        # the least-squares candidates are fitted without their training MSE (``_fit_lsq_path``), the BP one by ``fit``
        lsq = c["epochs"] == 0
        _same(m, HNFNRegressor(**{**kw, **c, "de": None}).fit(X, y), mse=not lsq)
        assert hasattr(m, "best_train_mse_") != lsq
        np.testing.assert_array_equal(m.predict(X), HNFNRegressor(**{**kw, **c, "de": None}).fit(X, y).predict(X))


def test_fit_lsq_path_equals_fit_then_ridge_path():
    """The shared path (one consequent design for the fit and its ridge path, no training MSE) gives
    the models of ``fit`` followed by ``ridge_path``, to the last digit, and leaves the training MSE unset."""
    X, y = _data(400, 5, seed=2)
    params = {"entropy_threshold": 0.1, "sigma_init": 0.3, "epochs": 0, "ridge": 1e-3, "max_rules": 6, "de": None, "random_state": 3}
    ridges = [1e-2, 1e-1]
    got = HNFNRegressor(**params)._fit_lsq_path(X, y, ridges)
    base = HNFNRegressor(**params).fit(X, y)
    want = [base] + base.ridge_path(X, y, ridges)
    assert len(got) == 3 and got[0].n_rules_ > 1
    for g, w in zip(got, want):
        _same(g, w, mse=False)
        assert not hasattr(g, "best_train_mse_")
    with pytest.raises(ValueError, match="epochs 0"):
        HNFNRegressor(**{**params, "epochs": 1})._fit_lsq_path(X, y, ridges)
