"""The attitude in the six-sub-model identifier's backbone (docs/identification.md, "The six
sub-models"): roll and pitch propagated by the Euler-angle kinematics from the model's own p̃, q̃,
r̃, entering the backbone through the restoring terms of Fossen's g(η). Checked against a hand
computation, against the plant's own attitude, and against finite differences."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hnfn_auv.ident import kernels as K
from hnfn_auv.ident.auv import RESTORING, auv_identifier, aux_of, simulate_auv_record
from hnfn_auv.ident.excitation import paper_excitation
from hnfn_auv.ident.identifier import CoupledIdentifier, SubModelSpec

DT = 0.1


@pytest.fixture(scope="module")
def rec():
    from hnfn_auv.vehicle import load_vehicle

    t, tau = paper_excitation(0)["set1"]
    return simulate_auv_record(load_vehicle("unsw-canberra"), tau, DT, seed=1)


@pytest.fixture(scope="module")
def model(rec):
    """The extended set at lag 2 with the restoring terms and one velocity product; the pure fit
    leaves backbone-only terms at 0, so they get least-squares coefficients here (every path used)."""
    m = auv_identifier("extended", DT, lags=2, attitude=True, products=("u*r",), candidates=False)
    m.fit(rec.tau, rec.nu_meas, aux_of(m, rec))
    for j in range(len(m.submodels)):
        X, y = m.regression_data(j, rec.tau, rec.nu_meas, aux_of(m, rec))
        A = np.column_stack([X, np.ones(len(y))])
        th = np.linalg.lstsq(A, y, rcond=None)[0]
        m.lin_[j] = np.concatenate([[th[-1]], th[:-1]])
    m._pack()
    return m


def _heun(phi, theta, y_prev, y_now):
    def f(ph, th, p, q, r):
        t = np.tan(th)
        return p + (q * np.sin(ph) + r * np.cos(ph)) * t, q * np.cos(ph) - r * np.sin(ph)

    f0 = f(phi, theta, *y_prev)
    f1 = f(phi + DT * f0[0], theta + DT * f0[1], *y_now)
    return phi + 0.5 * DT * (f0[0] + f1[0]), theta + 0.5 * DT * (f0[1] + f1[1])


def test_structure_and_bad_names():
    m = auv_identifier("extended", DT, lags=2, attitude=True)
    assert m.kinematics == "euler" and tuple(m.aux) == ("phi", "theta")
    for sm in m.submodels:  # the restoring terms enter the backbone only, after the other regressors
        assert sm.regressors[-3:] == RESTORING
    assert m.n_hnfn_ == [len(sm.regressors) - 3 for sm in m.submodels]
    assert not auv_identifier("extended", DT, lags=2, attitude=False).aux
    with pytest.raises(ValueError, match="'psi' is not an aux state"):
        CoupledIdentifier(("X",), ("p", "q", "r"), [SubModelSpec(o, ("X", o, "sin(psi)")) for o in "pqr"], DT,
                          aux={"phi": "p", "theta": "q"}, backbone=True)
    with pytest.raises(ValueError, match="kinematics='euler' needs"):
        CoupledIdentifier(("X",), ("p", "q"), [SubModelSpec(o, ("X", o)) for o in "pq"], DT,
                          aux={"phi": "p", "theta": "q"}, backbone=True, kinematics="euler")


def test_kinematics_match_a_hand_computation_and_the_plant(model, rec):
    """Fed the measured velocities but no attitude after the first sample, the identifier's φ̃, θ̃
    are Heun's rule on the Euler kinematics (to 1e-12), and follow the plant's true attitude; the
    integral of p alone (the aux states without the kinematics) does not."""
    oid = model.online()
    oid.reset(rec.nu_meas[0], a0=rec.att_meas[0])
    ip, iq, ir = (model.output_names.index(n) for n in "pqr")
    n = 600
    got, hand = np.empty((n, 2)), np.empty((n, 2))
    phi, theta = rec.att_meas[0]
    for k in range(n):
        oid.step(rec.tau[k], rec.nu_meas[k], a_meas=rec.att_meas[0] if k == 0 else None, adapt=False)
        got[k] = oid._st["aux"]
        if k:
            y = rec.nu_meas[:, [ip, iq, ir]]
            phi, theta = _heun(phi, theta, y[k - 1], y[k])
        hand[k] = phi, theta
    np.testing.assert_allclose(got, hand, rtol=0, atol=1e-12)
    err = np.degrees(np.sqrt(np.mean((got - rec.att[:n]) ** 2, axis=0)))
    assert err[0] < 0.05 and err[1] < 0.2, err
    integral = rec.att[0, 0] + DT * np.concatenate([[0.0], np.cumsum(rec.nu[:n - 1, ip])])
    assert np.degrees(np.sqrt(np.mean((integral - rec.att[:n, 0]) ** 2))) > 20 * err[0]


def test_restoring_regressors_match_a_hand_computation(model, rec):
    A = aux_of(model, rec)
    j = model.output_names.index("p")
    X, _ = model.regression_data(j, rec.tau, rec.nu_meas, A)
    regs = model.submodels[j].regressors
    ks = np.arange(model.max_lag, rec.t.size - 1)
    phi, theta = A[ks, 0], A[ks, 1]
    hand = {"sin(phi)cos(theta)": np.sin(phi) * np.cos(theta), "sin(theta)": np.sin(theta),
            "cos(phi)cos(theta)": np.cos(phi) * np.cos(theta)}
    for name, col in hand.items():
        np.testing.assert_allclose(X[:, regs.index(name)], col, rtol=0, atol=1e-15)
    # the compiled kernel computes the same values (inside their training range: not clipped)
    Nmax = max(len(s.regressors) for s in model.submodels)
    x, inside, raw = np.zeros(Nmax), np.zeros(Nmax), np.zeros(Nmax)
    k = 300
    hy = np.ascontiguousarray(rec.nu_meas[[k, k - 1]])
    hu = np.ascontiguousarray(rec.tau[[k, k - 1]])
    aux = np.ascontiguousarray(A[k])
    lin, _ = K.sub_regressors(model._SI, model._SF, model._RI, model._RF, j, hy, hu, aux, x, inside, raw)
    for name, col in hand.items():
        assert raw[regs.index(name)] == pytest.approx(col[k - model.max_lag], abs=1e-15)
    assert lin == pytest.approx(model.lin_[j][0] + model.lin_[j][1:] @ raw[:len(regs)], rel=1e-12)


def test_jacobians_match_finite_differences_and_save_load(model, rec, tmp_path):
    oid = model.online()
    oid.reset(rec.nu_meas[0], a0=rec.att_meas[0])
    for k in range(40):  # attitude measured only at the start: the kinematics carry it
        oid.step(rec.tau[k], rec.nu_meas[k], a_meas=rec.att_meas[0] if k == 0 else None, adapt=False)
    th = oid.parameter_vector()
    names = oid.parameter_names()
    assert "p:lin:sin(phi)cos(theta)" in names
    u_k, y_k = rec.tau[40], rec.nu_meas[40]
    Jp = oid.parameter_jacobian(u_k, y_k)
    base, _ = oid.predict_next(u_k, y_k)
    idx = sorted({names.index(f"{o}:lin:{t}") for o in "pqr" for t in RESTORING}
                 | set(np.linspace(0, th.size - 1, 20).astype(int)))
    for i in idx:
        t = th.copy()
        h = 1e-6 * max(1.0, abs(th[i]))
        t[i] += h
        oid.set_parameter_vector(t)
        fd = (oid.predict_next(u_k, y_k)[0] - base) / h
        oid.set_parameter_vector(th)
        np.testing.assert_allclose(Jp[:, i], fd, rtol=1e-4, atol=1e-7, err_msg=names[i])
    # the input sensitivity (the restoring terms do not depend on τ(k))
    a_k = rec.att_meas[40]
    Sa = model.sensitivity_at(u_k, y_k, a_k, u_prev=rec.tau[39])
    F = np.zeros((6, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-4
        F[:, i] = (model.predict_one(u_k + d, y_k, a_k, u_prev=rec.tau[39])
                   - model.predict_one(u_k - d, y_k, a_k, u_prev=rec.tau[39])) / 2e-4
    np.testing.assert_allclose(Sa, F, rtol=1e-6, atol=1e-10)
    # the kinematics are saved (format_version 3): the same free run after loading
    path = model.save(tmp_path / "m.json")
    doc = json.loads(path.read_text())
    assert doc["format_version"] == 3 and doc["kinematics"] == "euler"
    back = CoupledIdentifier.load(path)
    A = aux_of(model, rec)
    np.testing.assert_array_equal(back.predict(rec.tau, rec.nu_meas, A, "free_run"),
                                  model.predict(rec.tau, rec.nu_meas, A, "free_run"))


def test_a_bad_model_file_names_the_file_and_field(model, tmp_path):
    """A model file whose structure fails the identifier's own checks (an unknown kinematics, an
    aux function of an undeclared state) is a one-line error naming the file and what was expected."""
    d = model.to_dict()
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({**d, "kinematics": "rk4"}))
    with pytest.raises(ValueError, match=r"bad\.json: kinematics must be one of \(None, 'euler'\), got 'rk4'"):
        CoupledIdentifier.load(p)
    subs = [dict(s) for s in d["submodels"]]
    subs[0]["regressors"] = list(subs[0]["regressors"][:-1]) + ["sin(psi)"]
    p.write_text(json.dumps({**d, "submodels": subs}))
    with pytest.raises(ValueError, match=r"bad\.json: sub-model 'u': regressor 'sin\(psi\)': 'psi' is not an aux state"):
        CoupledIdentifier.load(p)
