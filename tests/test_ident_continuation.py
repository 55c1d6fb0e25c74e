"""The residual HNFN beyond its training range (``CoupledIdentifier.x_extrap``): flat at its clip
value (the default) or continued to first order, the tangent plane at the edge of the range —
its value and its input derivative there, the analytic sensitivity against central finite
differences beyond the range, the compiled free run of the simulation-error training equal to
``predict``, persistence, and the cross-validated choice between the two forms."""

import numpy as np
import pytest

from hnfn_auv.ident import simerror as S
from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.identifier import CoupledIdentifier


def _system(n, rng):
    """y(k+1) = 0.6 y(k) + tanh(2 u(k)) + 0.3 u(k)²: a nonlinearity the backbone cannot fit."""
    u = np.repeat(rng.uniform(-1.0, 1.0, n // 5 + 1), 5)[:n]
    y = np.zeros(n)
    for k in range(n - 1):
        y[k + 1] = 0.6 * y[k] + np.tanh(2.0 * u[k]) + 0.3 * u[k] ** 2
    return u[:, None], y[:, None]


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(5)
    u, y = _system(1500, rng)
    m = backbone_identifier(("u",), ("y",), 1.0, 1)
    recs = m._records(u, y, None)
    m.fit(u, y, None)
    m.models_[0] = m.residual_options(recs)[0][1]  # a one-step residual fit
    m._pack()
    assert np.any(m.models_[0].weights_)
    return m


def _edge(m, kind, lag=0):
    """(raw value of the upper clip edge, raw scale) of the sub-model's regressor of that kind and lag."""
    q = next(i for i, (k, _, l) in enumerate(m._RI) if k == kind and l == lag)
    off, sc = m._RF[q, 0], m._RF[q, 1]
    return off + m.x_clip * sc, sc


def _continued(m):
    c = m.copy()
    c.x_extrap = True
    c._pack()
    return c


def test_the_continuation_is_the_tangent_plane_at_the_edge(model):
    m, c = model, _continued(model)
    ue, sc = _edge(m, 0)
    y0 = np.array([0.2])
    p = lambda mm, u: float(mm.predict_one(np.array([u]), y0)[0])  # noqa: E731
    # inside the range the two forms are the same model
    for u in (ue - 0.5 * sc, ue - 0.01 * sc):
        assert p(c, u) == p(m, u)
    h = 1e-6 * sc
    slope_in = (p(m, ue - h) - p(m, ue - 3 * h)) / (2 * h)  # the derivative at the edge, from inside
    b = m.lin_[0][1 + next(i for i, (k, _, l) in enumerate(m._RI) if k == 0 and l == 0)]  # the backbone's coefficient
    for dlt in (0.1, 0.4, 1.0):
        u = ue + dlt * sc
        # clipped: beyond the edge only the backbone moves
        assert p(m, u) - p(m, ue) == pytest.approx(b * dlt * sc, rel=1e-9, abs=1e-12)
        # continued: the value at the edge plus its slope there
        assert p(c, u) - p(c, ue) == pytest.approx(slope_in * dlt * sc, rel=1e-5)
    # the continued residual really differs from the flat one (the test would not see a no-op)
    assert abs(slope_in - b) > 1e-3


@pytest.mark.parametrize("where", ["input beyond", "output beyond"])
def test_sensitivity_beyond_the_range_matches_finite_differences(model, where):
    """dŷ/du(k) analytic (``sensitivity_at``) against central differences: with the input beyond
    its range (the clipped regressor's slope), and with the fed-back output beyond it while the
    input is inside (the curvature term of the tangent plane)."""
    c = _continued(model)
    ue, su = _edge(c, 0)
    ye, sy = _edge(c, 1)
    u0, y0 = (ue + 0.3 * su, ye - 0.5 * sy) if where == "input beyond" else (ue - 0.4 * su, ye + 0.6 * sy)
    s = float(c.sensitivity_at(np.array([u0]), np.array([y0]))[0, 0])
    h = 1e-5 * su
    fd = (float(c.predict_one(np.array([u0 + h]), np.array([y0]))[0])
          - float(c.predict_one(np.array([u0 - h]), np.array([y0]))[0])) / (2 * h)
    assert s == pytest.approx(fd, rel=1e-5, abs=1e-9)
    assert abs(s - float(model.sensitivity_at(np.array([u0]), np.array([y0]))[0, 0])) > 1e-4  # not the clipped one


def test_compiled_free_run_persistence_and_training_of_a_continued_model(model):
    rng = np.random.default_rng(6)
    u, y = _system(400, rng)
    u = 1.7 * u  # the validation input leaves the estimation range
    c = _continued(model)
    P = c.predict(u, y, None, "free_run")
    Q, _ = S.free_run(c, u, y)
    np.testing.assert_allclose(Q[:, 0], P[c.max_lag + 1:, 0], rtol=0, atol=1e-12)
    assert np.max(np.abs(P - model.predict(u, y, None, "free_run"))[c.max_lag + 1:]) > 1e-3
    d = CoupledIdentifier.from_dict(c.to_dict())
    assert d.x_extrap and "x_extrap" not in model.to_dict()
    # a reader from before the continuation would clip the residual: the file says a newer version
    assert c.to_dict()["format_version"] == 4 and model.to_dict()["format_version"] < 4
    np.testing.assert_array_equal(d.predict(u, y, None, "free_run"), P)
    with pytest.raises(ValueError, match="x_extrap"):
        S.train_simulation_error(c, [(u, y, np.zeros((u.shape[0], 0)))], 10, 1)


def test_continued_forms_compete_in_the_cv_and_never_change_the_others(monkeypatch):
    """Every candidate with a residual is offered continued beyond its range: the other candidates'
    CV scores are exactly those without the offer, the chosen CV score is never worse, a continued
    form that ties its clipped form is never chosen over it, and a chosen continued model is
    continued after the final refit."""
    from hnfn_auv.ident import crossval as C

    rng = np.random.default_rng(2)
    u, y = _system(800, rng)
    y = y + 0.02 * rng.standard_normal(y.shape)

    def run(offer):
        monkeypatch.setattr(C, "CV_CONTINUED", offer)
        monkeypatch.setattr(C, "CV_HELD", False)  # the input-held forms: tests/test_ident_input_hold.py
        monkeypatch.setattr(C, "CV_ANT_TOP", 0)
        monkeypatch.setattr(C, "CV_ANT_PER_LAG", 0)
        monkeypatch.setattr(C, "CV_TRAIN_BUDGET", 1)  # the best pure backbone trained only: the test's time

        def make(n):
            m = backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 3})
            m.hnfn_candidates = list(m.hnfn_candidates)[:2]
            return m

        return C.select_cv(make, [u[:600]], [y[:600]], [u[600:]], [y[600:]], lags=(1,))

    m1, t1 = run(True)
    m0, t0 = run(False)
    cont = [k for k in t1 if k.endswith("+continued")]
    assert cont and not any(k.endswith("+continued") for k in t0)
    assert set(t1) - set(cont) == set(t0)
    for k in t0:
        assert t1[k]["fold_scores"] == t0[k]["fold_scores"], k
    base = {k: k[: -len(" +continued")] for k in cont}
    assert all(b in t1 for b in base.values())
    assert any(t1[k]["fold_scores"] != t1[b]["fold_scores"] for k, b in base.items())  # the held blocks see the edges
    s1, s0 = m1.selection_["cv_score_chosen"], m0.selection_["cv_score_chosen"]
    assert s1 <= s0 and not m0.x_extrap
    ch = m1.selection_["chosen"]
    assert m1.x_extrap == ch.endswith("+continued")
    if ch.endswith("+continued"):
        assert s1 < s0 and t1[ch]["cv_score"] < t1[base[ch]]["cv_score"]
    else:
        assert s1 == s0 and ch == m0.selection_["chosen"]
    # a continued form that fails the stability guard is never chosen: the choice is then the one
    # without the offer, and the forms the rule looked at are marked unstable
    monkeypatch.setattr(C, "_continuation_kept", lambda cont, flat, recs: False)
    m2, t2 = run(True)
    assert not m2.x_extrap and m2.selection_["chosen"] == m0.selection_["chosen"]
    assert m2.selection_["cv_score_chosen"] == s0
    flagged = [k for k, r in t2.items() if r.get("unstable")]
    assert all(k.endswith("+continued") and not t2[k]["admissible"] for k in flagged)
    assert bool(flagged) == any(t1[k]["admissible"] and t1[k]["cv_score"] < s0 for k in cont)


def test_the_stability_guard_of_a_continuation(model):
    """``_continuation_kept`` compares the free runs' prediction-guard counts: with the guard at
    half a range beyond the output's training range and an input 2.5× the estimation range, the
    continued model is held less often than the clipped one here, so it is kept; a model held more
    often than its reference (the roles swapped) is rejected."""
    from hnfn_auv.ident import crossval as C

    rng = np.random.default_rng(7)
    u, y = _system(300, rng)
    big = [(2.5 * u, y, np.zeros((u.shape[0], 0)))]
    flat, cont = model.copy(), _continued(model)
    for m in (flat, cont):
        m.y_clip = 0.5
        m._pack()
    n_flat, n_cont = S.free_run_clip_count(flat, big), S.free_run_clip_count(cont, big)
    assert n_cont < n_flat
    assert C._continuation_kept(cont, flat, big)
    assert not C._continuation_kept(flat, cont, big)


def test_parameter_jacobian_of_a_continued_model_beyond_the_range(model):
    """``OnlineIdentifier.parameter_jacobian`` of a continued model with its input beyond the range
    (the tangent plane's parameter derivative) against central finite differences of the prediction."""
    c = _continued(model)
    ue, su = _edge(c, 0)
    oid = c.online()
    u, y = np.array([ue + 0.5 * su]), np.array([0.2])
    for _ in range(3):
        oid.step(u, y, adapt=False)
    theta = oid.parameter_vector()
    names = oid.parameter_names()
    pred = oid.predict_next(u, y)[0]
    Jp = oid.parameter_jacobian(u, y)

    def at(t):
        oid.set_parameter_vector(t)
        return oid.predict_next(u, y)[0]

    h = 1e-6 * np.maximum(1.0, np.abs(theta))
    Fp = np.column_stack([(at(theta + e) - at(theta - e)) / (2 * e[p]) for p, e in enumerate(np.diag(h))])
    oid.set_parameter_vector(theta)
    np.testing.assert_array_equal(oid.predict_next(u, y)[0], pred)
    for kind in (":lin:", ":W[", ":c[", ":sigma["):
        cols = [i for i, n in enumerate(names) if kind in n]
        assert np.any(np.abs(Fp[:, cols]) > 0), kind
        np.testing.assert_allclose(Jp[:, cols], Fp[:, cols], rtol=1e-4, atol=1e-7 * np.max(np.abs(Fp[:, cols])) + 1e-12,
                                   err_msg=kind)
