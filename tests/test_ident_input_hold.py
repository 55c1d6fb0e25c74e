"""Inputs beyond their training range (``CoupledIdentifier.u_hold``): continued linearly by the
backbone (the default, ARX's extrapolation) or held at the edge of the range — the value and the
sensitivity dŷ/du there (zero beyond the edge, central finite differences inside), persistence, and
the cross-validated choice between the two forms (``crossval.HELD``) on a saturating and on a
linear system."""

import numpy as np
import pytest

from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.identifier import CoupledIdentifier
from test_ident_continuation import model  # noqa: F401  (a lag-1 backbone + one-step residual on a saturating system)


def _record(n, rng, f, wide=0, amp=2.5):
    """Piecewise-constant input, uniform in [−1, 1] except the first ``wide`` samples in [−amp, amp];
    y(k+1) = 0.6 y(k) + f(u(k))."""
    u = np.repeat(rng.uniform(-1.0, 1.0, n // 5 + 1), 5)[:n]
    u[:wide] = np.repeat(rng.uniform(-amp, amp, wide // 5 + 1), 5)[:wide]
    y = np.zeros(n)
    for k in range(n - 1):
        y[k + 1] = 0.6 * y[k] + f(u[k])
    return u[:, None], y[:, None]


def _held(m, on=True):
    c = m.copy()
    c.u_hold = on
    c._pack()
    return c


def _edges(m):
    """(lower, upper) raw edge of the input regressor at lag 0 (± x_clip of its scaling)."""
    q = next(i for i, (k, _, l) in enumerate(m._RI) if k == 0 and l == 0)
    off, sc = m._RF[q, 0], m._RF[q, 1]
    return off - m.x_clip * sc, off + m.x_clip * sc


def test_an_input_beyond_its_range_is_held_at_the_edge(model):
    m, h = model, _held(model)
    lo, hi = _edges(m)
    y0 = np.array([0.3])
    p = lambda mm, u: float(mm.predict_one(np.array([u]), y0)[0])  # noqa: E731
    s = lambda mm, u: float(mm.sensitivity_at(np.array([u]), y0)[0, 0])  # noqa: E731
    span = hi - lo
    for u in (lo + 0.1 * span, 0.5 * (lo + hi), hi - 0.1 * span):  # inside: the same model
        assert p(h, u) == p(m, u)
        assert s(h, u) == s(m, u)
        e = 1e-6 * span
        assert s(h, u) == pytest.approx((p(h, u + e) - p(h, u - e)) / (2 * e), rel=1e-5, abs=1e-7)
    for u, edge in ((hi + 0.3 * span, hi), (hi + 2.0 * span, hi), (lo - 0.7 * span, lo)):  # beyond: the edge's value, flat
        assert p(h, u) == pytest.approx(p(m, edge), rel=0, abs=1e-12)
        assert s(h, u) == 0.0
        assert p(m, u) != pytest.approx(p(m, edge), abs=1e-6)  # the default continues (the backbone's slope)
        assert s(m, u) != 0.0
    # the free run of a record beyond the range: exactly the unheld model's free run of the input clipped to the range
    rng = np.random.default_rng(8)
    u, y = _record(300, rng, lambda v: np.tanh(2.0 * v), wide=300)
    np.testing.assert_allclose(h.predict(u, y, None, "free_run"), m.predict(np.clip(u, lo, hi), y, None, "free_run"),
                               rtol=0, atol=1e-12)


def test_held_inputs_persist(model):
    h = _held(model)
    doc = h.to_dict()
    d = CoupledIdentifier.from_dict(doc)
    assert d.u_hold and "u_hold" not in model.to_dict()
    assert doc["format_version"] == 4 and model.to_dict()["format_version"] < 4  # older readers refuse it
    rng = np.random.default_rng(9)
    u, y = _record(200, rng, np.tanh, wide=200)
    np.testing.assert_array_equal(d.predict(u, y, None, "free_run"), h.predict(u, y, None, "free_run"))


def _select(monkeypatch, f, seed, offer=True):
    from hnfn_auv.ident import crossval as C

    monkeypatch.setattr(C, "CV_HELD", offer)
    monkeypatch.setattr(C, "CV_CONTINUED", False)
    monkeypatch.setattr(C, "CV_ANT_TOP", 0)
    monkeypatch.setattr(C, "CV_ANT_PER_LAG", 0)
    monkeypatch.setattr(C, "CV_TRAIN_BUDGET", 1)  # the best pure backbone trained only: the test's time
    rng = np.random.default_rng(seed)
    # the first block's input reaches ±2.5, the rest ±1: the held block of the first fold leaves its
    # training folds' input range, the others do not
    u, y = _record(800, rng, f, wide=200)
    y = y + 0.01 * rng.standard_normal(y.shape)

    def make(n):
        m = backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 3})
        m.hnfn_candidates = list(m.hnfn_candidates)[:1]
        return m

    return C.select_cv(make, [u[:600]], [y[:600]], [u[600:]], [y[600:]], lags=(1,))


def test_the_cv_holds_a_saturating_input_and_not_a_linear_one(monkeypatch):
    """On y(k+1) = 0.6 y + 1.5 tanh(u) the held forms win the fold whose held block leaves the
    training range and tie elsewhere: the CV chooses one, the final model is held, and its free run
    on a record with inputs up to twice the estimation range is below the linear continuation's.
    On the linear y(k+1) = 0.6 y + 0.8 u the held forms lose that fold: the model continues
    linearly. The candidates without the offer keep their scores exactly."""
    sat = lambda v: 1.5 * np.tanh(v)  # noqa: E731
    m1, t1 = _select(monkeypatch, sat, 4)
    m0, t0 = _select(monkeypatch, sat, 4, offer=False)
    held = [k for k in t1 if k.endswith("+inputs held")]
    assert held and set(t1) - set(held) == set(t0)
    for k in t0:
        assert t1[k]["fold_scores"] == t0[k]["fold_scores"], k
    pairs = [(t1[k]["fold_scores"], t1[k[: -len(" +inputs held")]]["fold_scores"]) for k in held]
    assert all(a[0] < b[0] and a[1:] == b[1:] for a, b in pairs)  # better in the fold that leaves the range, tied elsewhere
    assert m1.selection_["chosen"].endswith("+inputs held") and m1.u_hold and not m0.u_hold
    rng = np.random.default_rng(11)
    u, y = _record(400, rng, sat, wide=400, amp=5.0)
    err = lambda m: float(np.sqrt(np.nanmean((m.predict(u, y, None, "free_run", n_initial=4) - y)[4:] ** 2)))  # noqa: E731
    assert err(m1) < 0.7 * err(_held(m1, False))

    m2, t2 = _select(monkeypatch, lambda v: 0.8 * v, 5)
    assert not m2.u_hold and not m2.selection_["chosen"].endswith("+inputs held")
    assert any(t2[k]["fold_scores"][0] > t2[k[: -len(" +inputs held")]]["fold_scores"][0]
               for k in t2 if k.endswith("+inputs held"))
