"""Forward selection of product terms (ident/frols.py) and the product backbones of the blocked
cross-validation (ident/crossval.py)."""

import numpy as np
import pytest

from hnfn_auv.ident.crossval import FROLS_MAX_TERMS, FROLS_RIDGES, select_cv
from hnfn_auv.ident.frols import forward_select, product_pool
from hnfn_auv.ident.from_logs import backbone_identifier


def _siso(n, seed, f, noise=0.01):
    """u uniform in ±1, y(k+1) = f(y(k), u(k)) + noise (process noise, standard deviation ``noise``)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, n)
    y = np.zeros(n)
    for k in range(n - 1):
        y[k + 1] = f(y[k], u[k]) + noise * rng.standard_normal()
    return u, y


def test_forward_select_recovers_the_terms_of_a_polynomial_narx_system():
    # y(k+1) = 0.5 y + 0.4 u − 0.3 y² + 0.2 y u + noise; candidates beyond the forced linear part
    n = 3000
    u, y = _siso(n, 3, lambda y, u: 0.5 * y + 0.4 * u - 0.3 * y**2 + 0.2 * y * u)
    yk, uk, t = y[:-1], u[:-1], y[1:]
    names = ["y*y", "y*u", "u*u", "|y|*y", "y*y*y", "u*u*u"]
    cand = np.column_stack([yk**2, yk * uk, uk**2, np.abs(yk) * yk, yk**3, uk**3])
    order, err = forward_select(np.column_stack([yk, uk, np.ones(n - 1)]), cand, t, 4)
    assert {names[i] for i in order[:2]} == {"y*y", "y*u"}
    # the ERR of each term is its share of the target's energy; after the true terms only noise is left
    assert err[0] > err[1] > 1e-3 and all(e < 1e-5 for e in err[2:])
    # a hand check of the first ratio: the best single term's share of the linear residual's energy
    F = np.column_stack([yk, uk, np.ones(n - 1)])
    r = t - F @ np.linalg.lstsq(F, t, rcond=None)[0]
    w = cand[:, order[0]] - F @ np.linalg.lstsq(F, cand[:, order[0]], rcond=None)[0]
    assert err[0] == pytest.approx((w @ r) ** 2 / (w @ w) / (t @ t), rel=1e-6)


def test_forward_select_on_linear_data_takes_nothing_of_weight():
    n = 2000
    u, y = _siso(n, 4, lambda y, u: 0.7 * y + 0.3 * u)
    yk, uk = y[:-1], u[:-1]
    _, err = forward_select(np.column_stack([yk, uk, np.ones(n - 1)]), np.column_stack([yk**2, np.abs(yk) * yk]), y[1:], 2)
    assert sum(err) < 1e-5


def test_product_pool_names_every_pair_square_and_abs_term():
    assert product_pool(["u", "v"])[:5] == ("u*u", "u*v", "v*v", "|u|*u", "|v|*v")
    assert product_pool(["y"], ["d"]) == ("y*y", "|y|*y", "y*y*y", "d*d", "|d|*d", "y*d")


def test_input_products_predict_as_their_regression_data_and_give_the_exact_sensitivity():
    # a backbone with every kind of product term: the compiled one-step prediction equals the
    # backbone applied to the regression data, and dŷ/du matches central finite differences
    rng = np.random.default_rng(5)
    m = backbone_identifier(("d", "e"), ("y", "z"), 1.0, 1, products=product_pool(("y", "z"), ("d", "e")))
    U = rng.uniform(-1, 1, (300, 2))
    Y = rng.uniform(-1, 1, (300, 2))
    m.hnfn_candidates = []
    m.fit([U], [Y], None)
    for j, sm in enumerate(m.submodels):  # give every product term a coefficient
        prod = m._product_mask(j)
        m.lin_[j][1:][prod] = rng.uniform(-0.5, 0.5, prod.sum())
    m._pack()
    P = m.predict(U, Y, None, "one_step")
    for j in range(2):
        X, t = m.regression_data(j, U, Y, None)
        base = Y[m.max_lag:-1, j]
        assert np.allclose(P[m.max_lag + 1:, j], base + m.lin_[j][0] + X @ m.lin_[j][1:], atol=1e-12)
    u0, y0 = np.array([0.3, -0.4]), np.array([0.2, 0.5])
    S = m.sensitivity_at(u0, y0)
    h = 1e-6
    for i in range(2):
        du = np.zeros(2)
        du[i] = h
        fd = (m.predict_one(u0 + du, y0, u_prev=u0) - m.predict_one(u0 - du, y0, u_prev=u0)) / (2 * h)
        assert np.allclose(S[:, i], fd, atol=1e-6), (i, S[:, i], fd)


def test_cv_takes_input_product_terms_into_the_backbone():
    # y(k+1) = 0.7 y + 0.3 d − 0.2 d² + 0.15 y d: the input terms of the pool are found
    rng = np.random.default_rng(6)
    n = 1200
    d = np.repeat(rng.uniform(-1, 1, n // 10 + 1), 10)[:n]
    y = np.zeros(n)
    for k in range(n - 1):
        y[k + 1] = 0.7 * y[k] + 0.3 * d[k] - 0.2 * d[k] ** 2 + 0.15 * y[k] * d[k]
    y += 0.002 * rng.standard_normal(n)
    U, Y = d[:, None], y[:, None]
    make = lambda n: _no_residual(backbone_identifier(("d",), ("y",), 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), ("y",), 1.0, n, products=product_pool(("y",), ("d",))))  # noqa: E731
    model, _ = select_cv(make, [U[:900]], [Y[:900]], [U[900:]], [Y[900:]], lags=(1,), products=prod)
    assert sorted(model.selection_["products"]["y"]) == ["d*d", "y*d"]
    coef = dict(zip(model.submodels[0].regressors, model.lin_[0][1:]))
    assert coef["d*d"] == pytest.approx(-0.2, abs=0.01) and coef["y*d"] == pytest.approx(0.15, abs=0.01)


def _two_output_system(n, seed):
    rng = np.random.default_rng(seed)
    U = np.repeat(rng.uniform(-1, 1, n // 15 + 1), 15)[:n, None]
    Y = np.zeros((n, 2))
    for k in range(n - 1):
        Y[k + 1, 0] = 0.8 * Y[k, 0] + 0.2 * U[k, 0] - 0.3 * Y[k, 0] * Y[k, 1]
        Y[k + 1, 1] = 0.7 * Y[k, 1] + 0.3 * U[k, 0] + 0.2 * Y[k, 0] ** 2
    return U, Y + 0.002 * rng.standard_normal(Y.shape)


def test_cv_takes_the_true_product_terms_into_the_backbone():
    U, Y = _two_output_system(1200, 1)
    names = ("a", "b")
    make = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n, products=product_pool(names)))  # noqa: E731
    model, tried = select_cv(make, [U[:900]], [Y[:900]], [U[900:]], [Y[900:]], lags=(1,), products=prod)
    assert model.selection_["chosen"].startswith("lag 1 products")
    assert model.selection_["products"] == {"a": ["a*b"], "b": ["a*a"]}
    coef = [dict(zip(sm.regressors, lin[1:])) for sm, lin in zip(model.submodels, model.lin_)]
    assert coef[0]["a*b"] == pytest.approx(-0.3, abs=0.02) and coef[1]["a*a"] == pytest.approx(0.2, abs=0.02)
    assert all(abs(v) == 0.0 for c in coef for k, v in c.items() if "*" in k and k not in ("a*b", "a*a"))
    # admissible only within 1 % of the ARX reference on every output in every fold, as every candidate
    ch = tried[model.selection_["chosen"]]
    arx = np.array(tried["lag 1 [none,none]"]["fold_nrmse"])
    assert ch["admissible"] and np.all(np.array(ch["fold_nrmse"]) <= 1.01 * arx)
    # on a fresh record the free run is far better than ARX(1, 1) fitted on the same records
    from hnfn_auv.ident.arx import ARXModel

    Uf, Yf = _two_output_system(800, 9)
    arx_m = ARXModel(1, 1).fit(Y, U)
    e_h = np.sqrt(np.mean((model.predict(Uf, Yf, None, "free_run")[4:] - Yf[4:]) ** 2, axis=0))
    e_a = np.sqrt(np.mean((arx_m.simulate(Yf, Uf, "free_run", n_initial=4)[4:] - Yf[4:]) ** 2, axis=0))
    assert np.all(e_h < 0.25 * e_a), (e_h, e_a)


def _no_residual(m):
    m.hnfn_candidates = []  # the product backbones alone: keeps the test fast
    return m


def test_product_options_start_from_arx_and_add_terms_in_order():
    from hnfn_auv.ident.crossval import product_options

    U, Y = _two_output_system(600, 2)
    m = backbone_identifier(("d",), ("a", "b"), 1.0, 1, products=product_pool(("a", "b")))
    recs = m._records([U], [Y], None)
    m.fit([U], [Y], None)
    opts, terms = product_options(m, recs)
    for j in range(2):
        lin0 = opts[j][0][1]
        prod = m._product_mask(j)
        assert np.all(lin0[1:][prod] == 0.0)  # option 0 is the linear backbone, ARX itself
        nr = len(FROLS_RIDGES)
        nc = len(m.hnfn_candidates)
        assert len(opts[j]) == 1 + FROLS_MAX_TERMS * nr + nc and len(terms[j]) <= FROLS_MAX_TERMS
        # then one residual HNFN per candidate on the backbone with every term (least squares)
        for i in range(1 + FROLS_MAX_TERMS * nr, len(opts[j])):
            h, lin = opts[j][i]
            assert np.any(h.weights_) and np.array_equal(lin, opts[j][1 + (FROLS_MAX_TERMS - 1) * nr][1])
        for i in range(1, 1 + len(terms[j]) * nr):
            t = (i - 1) // nr + 1  # the first t terms, at ridge FROLS_RIDGES[(i - 1) % nr]
            nz = [m.submodels[j].regressors[q] for q in np.flatnonzero(opts[j][i][1][1:] * prod)]
            assert sorted(nz) == sorted(terms[j][:t])
        # a larger ridge shrinks the product coefficients
        c = [np.abs(opts[j][1 + r][1][1:][prod]).sum() for r in range(nr)]
        assert c[0] > c[-1]
