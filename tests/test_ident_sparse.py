"""Sparse backbones (``crossval.CV_SPARSE``, off by default): per sub-model the linear backbone reduced
to its own output's lags and the first t of its other regressors and the intercept in the order
forward selection takes them, least squares, every other coefficient 0. On a system whose
sub-models each read one other signal and no offset, the first term taken is that signal, the
coefficients equal a least-squares fit on those columns alone, the intercept stays 0; the options
keep their positions (padded); with the flag off the product family's options are unchanged."""

import numpy as np
import pytest

from hnfn_auv.ident import crossval as C
from hnfn_auv.ident.arx import lstsq_scaled
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.from_logs import backbone_identifier


def _system(n, rng):
    """a(k+1) = 0.8 a + 0.5 u + e, b(k+1) = 0.7 b + 0.3 a + e: a reads u, b reads a, neither an offset."""
    u = rng.uniform(-1, 1, n)
    a, b = np.zeros(n), np.zeros(n)
    for k in range(n - 1):
        a[k + 1] = 0.8 * a[k] + 0.5 * u[k] + 0.01 * rng.standard_normal()
        b[k + 1] = 0.7 * b[k] + 0.3 * a[k] + 0.01 * rng.standard_normal()
    return u[:, None], np.column_stack([a, b])


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(3)
    U, Y = _system(600, rng)
    m = backbone_identifier(("u",), ("a", "b"), 1.0, 1, products=product_pool(("a", "b")))
    m.fit(U, Y, None)
    return m, m._records(U, Y, None)


def test_first_term_is_the_true_driver_and_the_fit_is_least_squares_on_it(fitted):
    m, recs = fitted
    for j, driver in ((0, "u"), (1, "a")):
        X, y = m._pairs(j, recs)
        lin = np.flatnonzero(~m._product_mask(j))
        opts, kept = C.sparse_options(m, j, X, y, lin)
        assert len(opts) == len(kept) == C.SPARSE_MAX_TERMS
        assert kept[0] == [driver]
        own = m.submodels[j].regressors.index(m.submodels[j].output)
        cols = [own, m.submodels[j].regressors.index(driver)]
        v = opts[0][1]
        expect = lstsq_scaled(X[:, cols], y[:, None])[:, 0]
        np.testing.assert_allclose(v[1:][cols], expect, rtol=1e-12, atol=1e-15)
        assert v[0] == 0.0  # no intercept taken
        rest = np.ones(v.size - 1, dtype=bool)
        rest[cols] = False
        assert not np.any(v[1:][rest])  # every other coefficient (products included) exactly 0
        # increments: a(k+1) − a(k) = −0.2 a + 0.5 u; b: −0.3 b + 0.3 a
        true = {0: (-0.2, 0.5), 1: (-0.3, 0.3)}[j]
        np.testing.assert_allclose(v[1:][cols], true, atol=0.01)
        # later options take more terms, each kept list a prefix of the next (or a repeat: padding)
        for t in range(1, len(kept)):
            assert kept[t][:len(kept[t - 1])] == kept[t - 1]


def test_offered_only_with_the_flag(fitted, monkeypatch):
    m, recs = fitted
    monkeypatch.setattr(C, "CV_SPARSE", False)
    mo = m.copy()
    off, _ = C.product_options(mo, recs)
    labels_off = list(mo.candidate_labels_)
    monkeypatch.setattr(C, "CV_SPARSE", True)
    mm = m.copy()
    on, _ = C.product_options(mm, recs)
    for j in range(2):
        assert len(on[j]) == len(off[j]) + C.SPARSE_MAX_TERMS
        for (h0, v0), (h1, v1) in zip(off[j], on[j]):  # the options before them unchanged
            np.testing.assert_array_equal(v0, v1)
    assert mm.candidate_labels_[-C.SPARSE_MAX_TERMS:] == [f"sparse:{t}" for t in range(1, C.SPARSE_MAX_TERMS + 1)]
    assert "sparse:1" not in labels_off and mm.candidate_labels_[:len(labels_off)] == labels_off
    # the sparse options are pure backbones: no residual candidate
    n_res = len(mm.hnfn_candidates)
    assert all(C._product_residual(i, n_res) == -1 for i in range(len(on[0]) - C.SPARSE_MAX_TERMS, len(on[0])))
