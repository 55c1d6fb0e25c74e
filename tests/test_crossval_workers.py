"""The blocked cross-validation runs the folds of a candidate on threads (``crossval.CV_WORKERS``):
the worker count changes neither the chosen model nor any score."""

from __future__ import annotations

import json

import numpy as np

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
    monkeypatch.setattr(C, "CV_WORKERS", 8)
    with C._fold_pool(3) as ex:
        assert ex._max_workers == 3  # never more threads than folds
        assert C._fold_map(ex, lambda i: i * i, 3) == [0, 1, 4]  # results in fold order
