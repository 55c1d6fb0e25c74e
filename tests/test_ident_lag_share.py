"""Every lag gets its share of the cross-validation's training (``ident/crossval.py``:
``training_order``, ``CV_ANT_PER_LAG``)."""

from __future__ import annotations

import numpy as np

from hnfn_auv.ident import crossval as C
from hnfn_auv.ident.from_logs import backbone_identifier


def _cands():
    """(lag, combo, trained) keys of one output: combo (0,) the pure backbone, (i,) option i of
    feed (i - 1) % 3 + 1; as fitted, lag 3's candidates all score better than lag 2's."""
    score = {}
    for lag, base in ((2, 0.30), (3, 0.10)):
        score[(lag, (0,), False)] = base + 0.05
        for i in range(1, 10):
            score[(lag, (i,), False)] = base + 0.001 * i
    return score


def test_training_order_gives_every_lag_and_feed_its_share():
    score = _cands()
    ranked = sorted(score, key=score.get)
    group = lambda k: next(((i - 1) % 3 + 1 for i in k[1] if i), 0)  # noqa: E731
    first = [(3, (0,), False)]
    order = C.training_order(ranked, first, group, lambda k: k[0], score.get)
    assert sorted(order) == sorted(ranked) and order[0] == first[0]
    # round 0: the other pure backbone, then per feed the best of lag 3 and of lag 2 (lag 3 first: its score)
    assert order[1:8] == [(2, (0,), False), (3, (1,), False), (2, (1,), False), (3, (2,), False), (2, (2,), False),
                          (3, (3,), False), (2, (3,), False)]
    # a budget of 8 trains lag 2's best candidate of every feed; ranking by score alone would train lag 3's only
    assert {k for k in order[:8] if k[0] == 2 and k[1] != (0,)} == {(2, (1,), False), (2, (2,), False), (2, (3,), False)}
    assert not any(k[0] == 2 and k[1] != (0,) for k in ranked[:8])


def test_antecedent_stages_reach_every_lag(monkeypatch):
    """With CV_ANT_TOP = 1 and one lag's candidates better after the schedule, the other lag's best
    schedule-trained residual candidate also gets the antecedent stages (``CV_ANT_PER_LAG``)."""
    monkeypatch.setattr(C, "CV_ANT_TOP", 1)
    monkeypatch.setattr(C, "CV_HELD", False)
    monkeypatch.setattr(C, "CV_CONTINUED", False)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, 700)
    y = np.zeros(u.size)
    for k in range(1, u.size - 1):
        y[k + 1] = 0.5 * y[k] - 0.2 * y[k - 1] + np.tanh(2.0 * u[k])
    y = (y + 0.01 * rng.standard_normal(u.size))[:, None]

    def make(n):
        m = backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 3})
        m.hnfn_candidates = list(m.hnfn_candidates)[:1]  # a smaller search: the test's time
        return m

    _, tried = C.select_cv(make, [u[:525, None]], [y[:525]], [u[525:, None]], [y[525:]], lags=(1, 2))
    ant = [k for k in tried if k.endswith("+antecedents")]
    assert {k.split(" ")[1] for k in ant} == {"1", "2"}, ant
