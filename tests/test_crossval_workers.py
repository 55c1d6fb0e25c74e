"""The speed work in the blocked cross-validation changes no result: the folds of a candidate run
on threads (``crossval.CV_WORKERS``) and the worker count changes neither the chosen model nor any
score; an input-held form's free run shares its unheld form's run up to its first hold
(``crossval._free_runs_with_held``) and equals its own whole free run bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hnfn_auv.ident import crossval as C
from hnfn_auv.ident.from_logs import backbone_identifier


def _record(n, rng):
    """A one-output nonlinear system driven by a held random input (a residual worth fitting)."""
    u = np.repeat(rng.uniform(-1, 1, n // 8 + 1), 8)[:n]
    y = np.zeros((n, 1))
    for k in range(1, n - 1):
        y[k + 1, 0] = 0.7 * y[k, 0] + 0.3 * np.tanh(2.0 * u[k])
    return u[:, None], y + 0.001 * rng.standard_normal(y.shape)


def _select(monkeypatch, workers):
    monkeypatch.setattr(C, "CV_WORKERS", workers)
    u, y = _record(320, np.random.default_rng(3))
    model, tried = C.select_cv(lambda n: backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 3}),
                               [u[:240]], [y[:240]], [u[240:]], [y[240:]], lags=(1,))
    return model, tried


def test_worker_count_changes_no_choice_and_no_score(monkeypatch):
    m1, t1 = _select(monkeypatch, 1)
    m2, t2 = _select(monkeypatch, 2)
    # the search trained candidates and tried continued and input-held forms, on threads too
    assert any("+simulation-error" in k for k in t1) and any("+inputs held" in k for k in t1)
    assert any("+continued" in k for k in t1)
    assert list(t1) == list(t2)  # the same candidates in the same order
    assert json.dumps(t1, sort_keys=True) == json.dumps(t2, sort_keys=True)  # every score bit for bit
    assert m1.selection_["chosen"] == m2.selection_["chosen"]
    assert json.dumps(m1.to_dict(), sort_keys=True) == json.dumps(m2.to_dict(), sort_keys=True)


def test_fold_pool_size(monkeypatch):
    monkeypatch.setattr(C, "CV_WORKERS", 1)
    with C._fold_pool(4) as ex:
        assert ex is None  # one worker: the folds run in this thread
    monkeypatch.setattr(C, "CV_WORKERS", None)
    monkeypatch.setenv("HNFN_AUV_CV_WORKERS", "1")  # (identify_paper's worker processes)
    with C._fold_pool(4) as ex:
        assert ex is None
    monkeypatch.setattr(C, "CV_WORKERS", 8)
    with C._fold_pool(3) as ex:
        assert ex._max_workers == 3  # never more threads than folds
        assert C._fold_map(ex, lambda i: i * i, 3) == [0, 1, 4]  # results in fold order


def test_free_runs_with_held_equal_whole_runs_bit_for_bit():
    """The input-held form's free run continued from the unheld one's state at its first hold
    (``crossval._free_runs_with_held``) is the free run of the held model, bit for bit."""
    rng = np.random.default_rng(5)
    u, y = _record(600, rng)
    m = backbone_identifier(("u",), ("y",), 1.0, 2, hnfn={"max_rules": 3})
    small = np.abs(u[:, 0]) < 0.7  # trained on the inputs inside ±0.7: the held block leaves that range
    ut, yt = u[:300][small[:300]], y[:300][small[:300]]
    m.fit([ut], [yt])
    opts = m.residual_options(m._records([ut], [yt], None))
    m.models_[0] = opts[0][1]  # a residual HNFN (the hold acts on its inputs)
    m._pack()
    mh = C._packed_copy(m, u_hold=True)
    recs = m._records([u[300:450], u[450:]], [y[300:450], y[450:]], None)
    ks = [C._first_hold(mh, U_, *mh._prediction_layout()) for U_, _, _ in recs]
    assert ks[0] <= 4 < ks[1] < len(recs[1][0])  # a hold inside the measured start (whole runs); a shared part, then a hold
    P, Ph = C._free_runs_with_held(m, mh, recs, 4)
    for (U_, Y_, _), p, ph in zip(recs, P, Ph):
        np.testing.assert_array_equal(p, m.predict(U_, Y_, None, "free_run", n_initial=4))
        np.testing.assert_array_equal(ph, mh.predict(U_, Y_, None, "free_run", n_initial=4))
        assert not np.array_equal(p[1:], ph[1:])  # the hold changed the held form's run


def test_bad_worker_count_in_the_environment_is_a_one_line_error(monkeypatch):
    from hnfn_auv.io import HnfnAuvError

    monkeypatch.setattr(C, "CV_WORKERS", None)
    for bad in ("two", "0", "-1", "1.5"):
        monkeypatch.setenv("HNFN_AUV_CV_WORKERS", bad)
        with pytest.raises(HnfnAuvError, match="HNFN_AUV_CV_WORKERS: expected a positive integer"):
            with C._fold_pool(4):
                pass
    monkeypatch.setenv("HNFN_AUV_CV_WORKERS", " 1 ")
    with C._fold_pool(4) as pool:
        assert pool is None


def test_variant_copy_predicts_as_a_deep_copy_and_is_isolated_from_the_fold_model():
    """The scored variants are light copies of a fold model (``crossval._variant_copy``): they predict
    as a deep copy would, bit for bit, and later changes to the fold model (the next candidate's
    options applied to it) leave them as they were."""
    import copy

    rng = np.random.default_rng(6)
    u, y = _record(500, rng)
    m = backbone_identifier(("u",), ("y",), 1.0, 2, hnfn={"max_rules": 3})
    m.fit([u[:300]], [y[:300]])
    opts = m.residual_options(m._records([u[:300]], [y[:300]], None))
    m.models_[0] = opts[0][1]
    m._pack()
    recs = m._records([u[300:]], [y[300:]], None)
    for attrs in ({"u_hold": True}, {"x_extrap": True}):
        v = C._packed_copy(m, **attrs)
        d = copy.deepcopy(m)
        for k, val in attrs.items():
            setattr(d, k, val)
        d._pack()
        zero = [np.zeros_like(m.lin_[0])]
        s, sd = C._shrunk_copy(m, zero, [0.5]), C._shrunk_copy(copy.deepcopy(m), zero, [0.5])
        want = [x.predict(*recs[0], "free_run", n_initial=4) for x in (d, sd)]
        m.models_[0], m.lin_[0] = opts[0][2], m.lin_[0] + 0.1  # the fold model changed afterwards
        m._pack()
        for x, w in zip((v, s), want):
            x._pack()  # (repacked from its own lists)
            np.testing.assert_array_equal(x.predict(*recs[0], "free_run", n_initial=4), w)
        assert not np.array_equal(m.predict(*recs[0], "free_run", n_initial=4), want[0])
        m.models_[0], m.lin_[0] = opts[0][1], m.lin_[0] - 0.1
        m._pack()
