"""Sub-models whose residual HNFN reads only some of the backbone's regressors (its premises),
and the paper's input set as such premises on an ARX backbone (docs/identification.md): the
compiled kernels, the simulation-error kernel, the sensitivities and the parameter Jacobian agree
with finite differences; the paper-set family contains ARX; the fit never sees validation data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hnfn_auv.hnfn import HNFNRegressor
from hnfn_auv.ident import simerror as S
from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.auv import PAPER_INPUT_SET, AUVRecord, arx_baseline, auv_identifier, aux_of, fit_auv_identifier
from hnfn_auv.ident.identifier import CoupledIdentifier, SubModelSpec

NO_AUX = np.zeros((0, 0))


def _steps(rng, n, hold=(3, 15)):
    out = np.empty(n)
    k = 0
    while k < n:
        h = int(rng.integers(*hold))
        out[k:k + h] = rng.uniform(-1.0, 1.0)
        k += h
    return out


def _nonlinear_record(n, seed):
    rng = np.random.default_rng(seed)
    U = np.column_stack([_steps(rng, n), _steps(rng, n)])
    Y = np.zeros((n, 2))
    for k in range(1, n - 1):
        Y[k + 1, 0] = 0.8 * Y[k, 0] + 0.2 * np.tanh(2.0 * U[k, 0]) + 0.1 * U[k, 1] + 0.05 * Y[k - 1, 1]
        Y[k + 1, 1] = 0.7 * Y[k, 1] - 0.1 * Y[k, 0] ** 2 + 0.2 * U[k, 1]
    return U, Y + 0.001 * rng.standard_normal(Y.shape)


@pytest.fixture(scope="module")
def premise_model():
    """Backbone over a, b, y1, y2 at lags 0, 1; the HNFN of y1 reads (a, y1), that of y2 reads (y2, b@1);
    a non-zero residual HNFN on each, so every path is exercised."""
    regs = ("a", "b", "y1", "y2", "a@1", "b@1", "y1@1", "y2@1")
    subs = [SubModelSpec("y1", regs, premises=("a", "y1")), SubModelSpec("y2", regs, premises=("y2", "b@1"))]
    m = CoupledIdentifier(("a", "b"), ("y1", "y2"), subs, 0.1, backbone=True, y_clip=3.0, x_clip=1.0)
    U, Y = _nonlinear_record(1500, 0)
    m.fit(U, Y)  # no data set 2: the least-squares backbone with zero residuals
    for j in range(2):
        X, y = m.regression_data(j, U, Y, NO_AUX)
        lin = m.lin_[j]
        nh = m.n_hnfn_[j]
        m.models_[j] = HNFNRegressor(entropy_threshold=0.2, sigma_init=0.8, epochs=0, ridge=1e-2, de=None).fit(
            X[:, :nh], y - X @ lin[1:] - lin[0])
        assert np.any(m.models_[j].weights_)
    m._pack()
    return m


def test_premises_come_first_and_bad_premises_are_clear():
    sm = SubModelSpec("u", ("X", "u", "r", "u*r"), premises=("r", "X"))
    assert sm.regressors == ("r", "X", "u", "u*r")
    with pytest.raises(ValueError, match="premises"):
        SubModelSpec("u", ("X", "u"), premises=("q",))
    with pytest.raises(ValueError, match="premises"):
        SubModelSpec("u", ("X", "u", "u*u"), premises=("u*u",))
    with pytest.raises(ValueError, match="backbone family"):
        CoupledIdentifier(("X",), ("u",), [SubModelSpec("u", ("X", "u"), premises=("u",))], 0.1)


def test_kernels_agree_with_the_prediction_and_finite_differences(premise_model):
    m = premise_model
    assert m.n_hnfn_ == [2, 2] and m.models_[0].centers_.shape[1] == 2
    U, Y = _nonlinear_record(400, 5)
    # the simulation-error kernel reproduces the free run of predict
    P = m.predict(U, Y, None, "free_run")
    L = m.max_lag + 1
    Q, _ = S.free_run(m, U, Y)
    np.testing.assert_allclose(Q, P[L:], rtol=0, atol=1e-12)
    # its gradient through the recursion (backbone coefficients and the consequents of the
    # premises), for each sub-model with the other one made independent of its output (the
    # gradient follows a sub-model's own output only: exact for a decoupled model)
    for j in (0, 1):
        mj = m.copy()
        other = 1 - j
        own = mj.output_names[j]
        for q, r_ in enumerate(mj.submodels[other].regressors):
            if r_.split("@")[0] == own:
                mj.lin_[other][1 + q] = 0.0
        mj._pack()
        pb = S._Problem(mj, [(U, Y, NO_AUX)], 10, [j])
        assert pb.npar[j] == 1 + 8 + mj.models_[j].weights_.size
        th = pb.get()
        _, J, _ = pb.run(True)
        worst = 0.0
        for i in range(pb.n_par):
            t = th.copy()
            t[i] += 1e-6
            pb.set(t)
            rp = pb.run(False)[0][j]
            t[i] -= 2e-6
            pb.set(t)
            rm = pb.run(False)[0][j]
            fd = (rp - rm) / 2e-6
            worst = max(worst, float(np.max(np.abs(fd - J[j][:, i])) / (np.max(np.abs(fd)) + 1e-9)))
        pb.set(th)
        assert worst < 1e-5, (j, worst)
    # the input sensitivity: b enters y1 through the backbone only, a through both
    u0, y0 = np.array([0.3, -0.2]), np.array([0.1, 0.05])
    Sa = m.sensitivity_at(u0, y0)
    F = np.zeros((2, 2))
    for i in range(2):
        d = np.zeros(2)
        d[i] = 1e-5
        F[:, i] = (m.predict_one(u0 + d, y0, u_prev=u0) - m.predict_one(u0 - d, y0, u_prev=u0)) / 2e-5
    np.testing.assert_allclose(Sa, F, rtol=1e-5, atol=1e-9)
    assert abs(Sa[0, 1]) > 0.05  # the backbone-only input's coefficient is in it


def test_parameter_jacobian_and_save_load(premise_model, tmp_path):
    oid = premise_model.online()
    oid.reset([0.1, 0.05])
    U, Y = _nonlinear_record(50, 6)
    for k in range(10):
        oid.step(U[k], Y[k], adapt=False)
    th = oid.parameter_vector()
    names = oid.parameter_names()
    assert th.size == len(names) and "y1:lin:b" in names and "y1:c[0,1]" in names and "y1:c[0,2]" not in names
    Jp = oid.parameter_jacobian(U[10], Y[10])
    base, _ = oid.predict_next(U[10], Y[10])
    for i in np.linspace(0, th.size - 1, 25).astype(int):
        t = th.copy()
        t[i] += 1e-6
        oid.set_parameter_vector(t)
        fd = (oid.predict_next(U[10], Y[10])[0] - base) / 1e-6
        oid.set_parameter_vector(th)
        np.testing.assert_allclose(Jp[:, i], fd, rtol=1e-4, atol=1e-6)
    path = premise_model.save(tmp_path / "m.json")
    doc = json.loads(path.read_text())
    assert doc["format_version"] == 2 and doc["submodels"][1]["premises"] == ["y2", "b@1"]
    back = CoupledIdentifier.load(path)
    np.testing.assert_array_equal(back.predict(U, Y, None, "free_run"), premise_model.predict(U, Y, None, "free_run"))


def _linear_auv_record(n, seed, noise=0.0005):
    """A stable linear ARX(1, 1) system with the AUV's signal names (X, M, N -> u, v, w, p, q, r)."""
    rng = np.random.default_rng(seed)
    tau = np.column_stack([_steps(rng, n) for _ in range(3)])
    A = 0.85 * np.eye(6) + 0.03 * np.roll(np.eye(6), 1, axis=1)
    B = np.array([[0.2, 0, 0], [0, 0, 0.05], [0, 0.05, 0], [0, 0.02, 0.02], [0, 0.2, 0], [0, 0, 0.2]])
    nu = np.zeros((n, 6))
    for k in range(n - 1):
        nu[k + 1] = A @ nu[k] + B @ tau[k] + noise * rng.standard_normal(6)
    z = np.zeros((n, 2))
    return AUVRecord(t=np.arange(n) * 0.1, tau=tau, nu=nu, att=z, nu_meas=nu.copy(), att_meas=z, dt=0.1)


@pytest.fixture(scope="module")
def linear_records():
    return [_linear_auv_record(n, s) for n, s in ((600, 1), (300, 2), (400, 3))]


@pytest.fixture(scope="module")
def linear_fit(linear_records):
    r1, r2, _ = linear_records
    return fit_auv_identifier("paper", r1, r2, lags=(1, 2))


def test_paper_set_family_contains_arx(linear_fit, linear_records):
    r1, r2, rv = linear_records
    m = linear_fit
    assert {sm.output: sm.premises for sm in m.submodels} == PAPER_INPUT_SET
    # the backbone reads every measured signal: the ARX regressors
    assert all(set(sm.regressors) >= {"X", "M", "N", "u", "v", "w", "p", "q", "r"} for sm in m.submodels)
    k0 = 3
    P = m.predict(rv.tau, rv.nu_meas, aux_of(m, rv), "free_run", n_initial=k0)
    e = np.sqrt(np.mean((P[k0:] - rv.nu[k0:]) ** 2, axis=0))
    # within 2 % of its ARX baseline (orders by the same cross-validation, fitted on the same records)
    Q = arx_baseline(m, r1, r2).simulate(rv.nu_meas, rv.tau, "free_run", n_initial=k0)
    a = np.sqrt(np.mean((Q[k0:] - rv.nu[k0:]) ** 2, axis=0))
    assert np.all(e <= 1.02 * a), (e / a)
    # the paper's regressors alone cannot: they leave out the coupling the system has
    assert auv_identifier("paper-regressors").submodels[3].regressors == ("p",)


def test_six_submodels_recover_the_arx_system(linear_fit, linear_records):
    """On data from an ARX(1, 1) system the six-sub-model identifier's blocked cross-validation
    keeps no residual HNFN; its reference is ARX(n, n) (the pure backbone: least squares on the
    estimation records), and what it returns recovers the system: the product family it may take
    (a CV gain of 1.9 % beyond one standard error on this noise, measured 2026-12-16) predicts one
    step ahead as the system does, to well within the process noise, and as its ARX does."""
    r1, r2, _ = linear_records
    m = linear_fit
    sel = m.selection_
    assert sel["rule"] == "blocked cross-validation" and sel["folds"] == 4
    assert all(v == -1 for v in m.selected_.values())  # no residual HNFN
    assert all(not any(t.startswith("sin(") or t.startswith("cos(") for t in ts)
               for ts in sel.get("products", {}).values())  # no attitude term: the records have no attitude
    n = m.arx_reference_["na"]
    assert n == m.arx_reference_["nb"] and m.arx_reference_["fitted_on"] == "estimation"
    # folds over the two estimation records only, each cut into 4 equal blocks held out in turn
    held = sorted(tuple(b) for f in sel["fold_blocks"] for b in f["held"])
    assert held == [(r, a, a + q) for r, q in ((0, 150), (1, 75)) for a in range(0, 4 * q, q)]
    # it recovers the system: its one-step prediction on the validation record is the noise-free
    # A nu(k) + B tau(k) to well within the process noise (std 0.0005)
    rv = linear_records[2]
    A = 0.85 * np.eye(6) + 0.03 * np.roll(np.eye(6), 1, axis=1)
    B = np.array([[0.2, 0, 0], [0, 0, 0.05], [0, 0.05, 0], [0, 0.02, 0.02], [0, 0.2, 0], [0, 0, 0.2]])
    truth = rv.nu_meas[:-1] @ A.T + rv.tau[:-1] @ B.T
    L = m.max_lag + 1
    P = m.predict(rv.tau, rv.nu_meas, aux_of(m, rv), "one_step")
    assert float(np.sqrt(np.mean((P[L:] - truth[L - 1:]) ** 2))) < 0.3 * 0.0005
    arx = arx_baseline(m, r1, r2)
    U, Y = r1.tau, r1.nu_meas
    np.testing.assert_allclose(m.predict(U, Y, aux_of(m, r1), "one_step")[L:], arx.simulate(Y, U, "one_step")[L:], atol=5e-4)


def test_paper_set_fit_sees_no_validation_data(linear_fit, linear_records, monkeypatch):
    # identify_paper's fit with a poisoned validation record gives the model fitted without it
    from functools import partial

    from hnfn_auv.ident import experiments

    monkeypatch.setattr(experiments, "fit_auv_identifier", partial(fit_auv_identifier, lags=(1, 2)))  # (the test's lags)
    r1, r2, rv = linear_records
    bad = AUVRecord(**{**rv.__dict__, "nu_meas": rv.nu_meas * 40.0 + 1.0, "tau": rv.tau[::-1].copy()})
    m = experiments._fit("paper", {"set1": r1, "set2": r2, "validation": bad}, 0.1, {}, True)
    assert json.dumps(m.to_dict(), sort_keys=True) == json.dumps(linear_fit.to_dict(), sort_keys=True)
    assert m.selection_ == linear_fit.selection_ and m.lags_tried_ == linear_fit.lags_tried_
