"""Degree-3 product terms of the backbone (``kernels.KIND_TRIPLE``, ``frols.product_pool``) and
product backbones in the simulation-error training (``ident.simerror``): a cubic restoring force
selected by the cross-validation extrapolates beyond the estimation amplitude, the Jacobian
through the recursion of product terms matches finite differences, and a model with degree-3
terms survives save/load."""

import numpy as np
import pytest

from hnfn_auv.ident import simerror as S
from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.crossval import product_options, select_cv
from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.identifier import CoupledIdentifier


def _duffing(u):
    """A hardening spring, discretised: y(k+1) = 1.6 y(k) − 0.8 y(k−1) + 0.1 u(k) − 0.15 y(k)³."""
    y = np.zeros(u.size)
    for k in range(1, u.size - 1):
        y[k + 1] = 1.6 * y[k] - 0.8 * y[k - 1] + 0.1 * u[k] - 0.15 * y[k] ** 3
    return y


def _steps(rng, n, amp, hold=10):
    return np.repeat(rng.uniform(-amp, amp, n // hold + 1), hold)[:n]


def test_product_pool_has_the_degree_3_terms_of_the_outputs():
    assert product_pool(["y"]) == ("y*y", "|y|*y", "y*y*y")
    pool = product_pool(["a", "b"], ["d"])
    assert pool[5:9] == ("a*a*a", "a*a*b", "a*b*b", "b*b*b")
    assert not any(p.count("*") == 2 and "d" in p for p in pool)  # degree 3 of the outputs only


def test_a_degree_3_term_of_an_input_is_a_one_line_error():
    with pytest.raises(ValueError, match=r"'y\*y\*d'.*three outputs"):
        backbone_identifier(("d",), ("y",), 1.0, 1, products=("y*y*d",))


def _no_residual(m):
    m.hnfn_candidates = []  # the product backbones alone: keeps the test fast
    return m


def test_cv_selects_the_cube_and_its_free_run_extrapolates_far_better_than_arx():
    rng = np.random.default_rng(4)
    u = _steps(rng, 1500, 1.0)
    y = _duffing(u) + 0.002 * rng.standard_normal(u.size)
    U, Y = u[:, None], y[:, None]
    make = lambda n: _no_residual(backbone_identifier(("u",), ("y",), 1.0, n))  # noqa: E731
    # the product family with its residual HNFN candidates (the plain family without, for speed)
    prod = lambda n: backbone_identifier(("u",), ("y",), 1.0, n, products=product_pool(("y",)))  # noqa: E731
    model, tried = select_cv(make, [U[:1100]], [Y[:1100]], [U[1100:]], [Y[1100:]], lags=(2,), products=prod)
    assert any(k.startswith("lag 2 products [products:3+") for k in tried)  # product backbone + residual HNFN
    assert model.selection_["chosen"].startswith("lag 2 products")
    assert "y*y*y" in model.selection_["products"]["y"]
    coef = dict(zip(model.submodels[0].regressors, model.lin_[0][1:]))
    assert coef["y*y*y"] == pytest.approx(-0.15, abs=0.03)
    # product candidates also compete after the simulation-error schedule
    assert any(k.startswith("lag 2 products") and k.endswith("+simulation-error") for k in tried)
    # a fresh record 1.6x the estimation amplitude: the cube is not held at its training range
    uf = _steps(np.random.default_rng(11), 1500, 1.6)
    yf = _duffing(uf)
    Uf, Yf = uf[:, None], yf[:, None]
    assert np.max(np.abs(yf)) > 1.3 * np.max(np.abs(y))
    arx = ARXModel(2, 2).fit(Y, U)
    e_h = np.sqrt(np.mean((model.predict(Uf, Yf, None, "free_run")[4:, 0] - yf[4:]) ** 2))
    e_a = np.sqrt(np.mean((arx.simulate(Yf, Uf, "free_run", n_initial=4)[4:, 0] - yf[4:]) ** 2))
    assert e_h < 0.2 * e_a, (e_h, e_a)


def _two_output(n, seed):
    rng = np.random.default_rng(seed)
    U = _steps(rng, n, 1.0, 15)[:, None]
    Y = np.zeros((n, 2))
    for k in range(n - 1):
        a, b = Y[k]
        Y[k + 1, 0] = 0.8 * a + 0.2 * U[k, 0] - 0.2 * a * b - 0.1 * a ** 3
        Y[k + 1, 1] = 0.7 * b + 0.3 * U[k, 0] + 0.1 * a * a - 0.05 * a * b * b
    return U, Y + 0.002 * rng.standard_normal(Y.shape)


def _product_model():
    """A fitted two-output product backbone with every output-product kind in a's terms (nonzero)
    and b's sub-model reading no a (coefficients 0): then the block gradient of each sub-model
    is its exact gradient (θ_a does not reach b; θ_b reaches a, whose error is not in b's block)."""
    U, Y = _two_output(600, 2)
    terms = ("a*b", "|a|*a", "a*a*a", "a*b*b", "b*b*b")
    m = backbone_identifier(("d",), ("a", "b"), 1.0, 2, products=terms)
    recs = m._records([U], [Y], None)
    m.fit([U], [Y], None)
    opts, _ = product_options(m, recs)
    for j in range(2):  # every product term in: least squares on all of them
        X, y = m._pairs(j, recs)
        th = np.linalg.lstsq(np.column_stack([X, np.ones(len(X))]), y, rcond=None)[0]
        m.models_[j], m.lin_[j] = opts[j][0][0], np.concatenate([[th[-1]], th[:-1]])
    regs_b = m.submodels[1].regressors
    m.lin_[1][1:][[i for i, r in enumerate(regs_b) if "a" in r and r != "b*b*b"]] = 0.0
    m._pack()
    return m, recs, U, Y


@pytest.mark.parametrize("window", [10, None])
def test_gradient_through_product_terms_matches_finite_differences(window):
    from test_ident_simerror import _fd_errors

    m, recs, U, Y = _product_model()
    P = m.predict(U, Y, None, "free_run")
    Q, _ = S.free_run(m, U, Y)
    np.testing.assert_allclose(Q, P[m.max_lag + 1:], rtol=0, atol=1e-12)
    assert S.supports(m)
    for j in range(2):
        pb = S._Problem(m, recs, window, [j])
        assert pb.frozen[j].size == (0 if j == 0 else 4)  # b's product terms with a are out
        err, J = _fd_errors(_OneBlock(pb, j))
        live = np.setdiff1d(np.arange(pb.n_par), pb.frozen[j])
        assert np.max(err[live]) < 1e-5, err
        assert np.all(J[:, pb.frozen[j]] == 0.0)  # the terms left out: zero columns, never moved
    m1, recs1 = _single_output_product_model()
    for w in (10, None):
        err, _ = _fd_errors(S._Problem(m1, recs1, w, [0]))
        assert np.max(err) < 1e-5


class _OneBlock:
    """A view of a problem whose residuals and Jacobian are sub-model ``j``'s, as ``_fd_errors`` reads them."""

    def __init__(self, pb, j):
        self.pb, self.j, self.n_par = pb, j, pb.n_par

    def get(self):
        return self.pb.get()

    def set(self, th):
        self.pb.set(th)

    def run(self, jac):
        r, J, c = self.pb.run(jac)
        return [r[self.j]], ([J[self.j]] if jac else None), c


def _spring_model(seed):
    """A lag-2 product-family model of the hardening spring, fitted (product coefficients 0), and its record."""
    rng = np.random.default_rng(seed)
    u = _steps(rng, 800, 1.0)
    y = _duffing(u) + 0.002 * rng.standard_normal(u.size)
    m = backbone_identifier(("u",), ("y",), 1.0, 2, products=product_pool(("y",)))
    recs = m._records([u[:, None]], [y[:, None]], None)
    m.fit([u[:, None]], [y[:, None]], None)
    return m, recs


def _single_output_product_model():
    m, recs = _spring_model(5)
    X, t = m._pairs(0, recs)
    th = np.linalg.lstsq(np.column_stack([X, np.ones(len(X))]), t, rcond=None)[0]
    m.lin_[0] = np.concatenate([[th[-1]], th[:-1]])  # every term in (y², |y|y, y³)
    m._pack()
    return m, recs


def test_terms_left_out_stay_out_of_the_simulation_error_training():
    m, recs = _spring_model(7)
    opts, terms = product_options(m, recs)
    m.models_[0], m.lin_[0] = opts[0][1][0], opts[0][1][1].copy()  # the first forward-selected term only
    m._pack()
    before = m.lin_[0].copy()
    S.train_schedule(m, recs)
    prod = np.concatenate([[False], m._product_mask(0)])
    assert np.all(m.lin_[0][prod & (before == 0.0)] == 0.0)
    assert np.any(m.lin_[0] != before)


def test_a_model_with_degree_3_terms_survives_save_and_load(tmp_path):
    m, _, U, Y = _product_model()
    path = m.save(tmp_path / "model.json")
    m2 = CoupledIdentifier.load(path)
    assert m2.submodels[0].regressors == m.submodels[0].regressors
    np.testing.assert_array_equal(m2.predict(U, Y, None, "free_run"), m.predict(U, Y, None, "free_run"))
