"""The on-line identifier's prediction API (what the model-based controllers linearise) on a model
WITH the linear backbone: the one-step prediction equals the identifier's own predict and step, and
its input and parameter Jacobians equal finite differences of that prediction."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from hnfn_auv.ident.auv import auv_identifier, aux_of, simulate_auv_record
from hnfn_auv.ident.excitation import paper_excitation
from hnfn_auv.vehicle import load_vehicle


@pytest.fixture(scope="module")
def fitted():
    """The extended set's backbone family at lag 2 (every velocity and input at k and k−1),
    with a non-zero residual HNFN in every sub-model (random consequents added), so that both
    parts of the model and the lag ordering are exercised."""
    veh = load_vehicle("unsw-canberra")
    ex = paper_excitation(0)
    recs = [simulate_auv_record(veh, ex[k][1][:700], 0.1, seed=i) for i, k in enumerate(list(ex)[:3])]
    m = auv_identifier("extended", 0.1, lags=2)
    r1, r2, r3 = recs
    m.fit(r1.tau, r1.nu_meas, aux_of(m, r1), r2.tau, r2.nu_meas, aux_of(m, r2))
    assert m.backbone and m.max_lag == 1 and any(np.any(lin[1:] != 0) for lin in m.lin_)
    rng = np.random.default_rng(0)
    for mod in m.models_:
        if mod.centers_.shape[0] == 1:  # the "no residual" HNFN has one rule: give it a second one
            c = np.asarray(mod.centers_, dtype=float)
            mod.centers_ = np.vstack([c, c + 0.3])
            mod.sigmas_ = np.full_like(mod.centers_, 0.8)
            mod.weights_ = np.zeros((mod.weights_.shape[0], 2))
        mod.weights_ = mod.weights_ + 0.05 * rng.standard_normal(mod.weights_.shape)
    m._pack()
    return m, r3


def _online_at(m, rec, k):
    """An on-line identifier that has stepped (without learning) through samples 0..k−1 of ``rec``."""
    A = aux_of(m, rec)
    oid = m.online()
    oid.reset(rec.nu_meas[0], a0=A[0])
    for i in range(k):
        oid.step(rec.tau[i], rec.nu_meas[i], a_meas=A[i], adapt=False)
    return oid, A


def test_predict_next_is_the_identifiers_own_prediction_and_leaves_the_state(fitted):
    m, rec = fitted
    k = 150
    oid, A = _online_at(m, rec, k)
    state = oid._SB.copy()
    pred, J = oid.predict_next(rec.tau[k], rec.nu_meas[k], A[k])
    np.testing.assert_array_equal(oid._SB, state)  # nothing learnt, nothing advanced
    batch = m.predict(rec.tau[:k + 2], rec.nu_meas[:k + 2], A[:k + 2], "one_step")
    np.testing.assert_allclose(pred, batch[k + 1], rtol=1e-12, atol=1e-15)
    twin = copy.deepcopy(oid)
    np.testing.assert_allclose(pred, twin.step(rec.tau[k], rec.nu_meas[k], a_meas=A[k], adapt=False), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(J, twin.sensitivity(), rtol=1e-12, atol=1e-15)
    # the rollout's first sample is the same prediction; later samples feed back the model's own
    P, J0 = oid.rollout(np.tile(rec.tau[k], (5, 1)), rec.nu_meas[k], A[k])
    np.testing.assert_allclose(P[0], pred, rtol=1e-12)
    np.testing.assert_allclose(J0, J, rtol=1e-12)
    free = m.predict(rec.tau[:k + 6], np.vstack([rec.nu_meas[:k + 1], np.full((5, 6), np.nan)]),
                     np.vstack([A[:k + 1], np.full((5, A.shape[1]), np.nan)]), "one_step")
    np.testing.assert_allclose(P[1:4], free[k + 2:k + 5], rtol=1e-10, atol=1e-13)


def test_input_and_parameter_jacobians_match_finite_differences(fitted):
    m, rec = fitted
    k = 300
    oid, A = _online_at(m, rec, k)
    u, y, a = rec.tau[k].copy(), rec.nu_meas[k], A[k]
    pred, J = oid.predict_next(u, y, a)
    scale = np.array([1e-3, 1e-4, 1e-4])  # inputs in N, N m
    F = np.empty_like(J)
    for i in range(3):
        d = np.zeros(3)
        d[i] = scale[i]
        F[:, i] = (oid.predict_next(u + d, y, a)[0] - oid.predict_next(u - d, y, a)[0]) / (2 * scale[i])
    assert np.all(np.abs(J[[0, 4, 5], [0, 1, 2]]) > 0)
    np.testing.assert_allclose(J, F, rtol=1e-6, atol=1e-10)

    theta = oid.parameter_vector()
    names = oid.parameter_names()
    assert len(names) == theta.size and "q:lin:M" in names and "q:lin:q@1" in names
    Jp = oid.parameter_jacobian(u, y, a)
    assert Jp.shape == (6, theta.size)
    Fp = np.empty_like(Jp)
    h = 1e-6 * np.maximum(1.0, np.abs(theta))
    for p in range(theta.size):
        t = theta.copy()
        t[p] += h[p]
        oid.set_parameter_vector(t)
        hi = oid.predict_next(u, y, a)[0]
        t[p] -= 2 * h[p]
        oid.set_parameter_vector(t)
        lo = oid.predict_next(u, y, a)[0]
        Fp[:, p] = (hi - lo) / (2 * h[p])
    oid.set_parameter_vector(theta)
    np.testing.assert_array_equal(oid.predict_next(u, y, a)[0], pred)
    for kind in (":lin:", ":W[", ":c[", ":sigma["):
        cols = [i for i, n in enumerate(names) if kind in n]
        assert np.any(np.abs(Jp[:, cols]) > 0), kind
        np.testing.assert_allclose(Jp[:, cols], Fp[:, cols], rtol=1e-4, atol=1e-8 * np.max(np.abs(Fp[:, cols])) + 1e-12,
                                   err_msg=kind)
    # the backbone's coefficient of the lagged pitch rate is the regressor's value
    assert Jp[4, names.index("q:lin:q@1")] == pytest.approx(rec.nu_meas[k - 1, 4], rel=1e-12)


def test_rollout_responses_and_a_clipped_input(fitted):
    m, rec = fitted
    k = 200
    oid, A = _online_at(m, rec, k)
    y, a = rec.nu_meas[k], A[k]
    tau = np.tile(rec.tau[k], (6, 1))
    h = np.array([1e-3, 1e-4, 1e-4])
    _, G = oid.responses(tau, h, held=False, y_meas=y, a_meas=a)
    for i in range(3):
        tp, tm = tau.copy(), tau.copy()
        tp[0, i] += h[i]
        tm[0, i] -= h[i]
        F = (oid.rollout(tp, y, a)[0] - oid.rollout(tm, y, a)[0]) / (2 * h[i])
        # row 0 is the analytic sensitivity (central differences); the later rows are, as documented,
        # one-sided directional derivatives with step h (rtol 2e-3 against central differences held
        # only by chance: 1 % off on this model since 2026-12-16)
        np.testing.assert_allclose(G[0, :, i], F[0], rtol=2e-3, atol=1e-9)
        F1 = (oid.rollout(tp, y, a)[0] - oid.rollout(tau, y, a)[0]) / h[i]
        np.testing.assert_allclose(G[1:, :, i], F1[1:], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(G[1:, :, i], F[1:], rtol=2e-2, atol=1e-6)
    # an input outside the training range: the residual HNFN is held at its clip, the Jacobian is
    # the backbone's coefficient alone; far outside, the prediction guard holds q̂ and dq̂/du = 0;
    # finite differences of the prediction agree in both cases
    j_q = [s.output for s in m.submodels].index("q")
    col = list(m.submodels[j_q].regressors).index("M")
    for factor, expected in ((1.3, m.lin_[j_q][1 + col]), (50.0, 0.0)):
        u = rec.tau[k].copy()
        u[1] = factor * np.max(np.abs(rec.tau[:, 1]))
        _, J = oid.predict_next(u, y, a)
        d = np.array([0.0, 1e-3, 0.0])
        F = (oid.predict_next(u + d, y, a)[0] - oid.predict_next(u - d, y, a)[0]) / 2e-3
        np.testing.assert_allclose(J[:, 1], F, rtol=1e-6, atol=1e-12)
        assert J[4, 1] == pytest.approx(expected, rel=1e-12, abs=1e-15), factor
