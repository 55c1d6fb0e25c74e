"""Every lag gets its share of the cross-validation's training (``ident/crossval.py``:
``training_order``, ``CV_ANT_PER_LAG``), and the opt-in 1-SE rule across lags
(``lowest_lag_within_one_se``, ``CV_LAG_ONE_SE``, off by default)."""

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


def test_one_se_rule_across_lags():
    lag = lambda k: k[0]  # noqa: E731
    folds = {(3, "a"): [0.1005, 0.1394, 0.0620, 0.0807],  # N–P 2's lag-3 best and lag-2 best (estimation CV, 2026-12-16)
             (2, "a"): [0.1484, 0.1012, 0.0985, 0.0497],
             (2, "b"): [0.30, 0.30, 0.30, 0.30]}
    ranked = sorted(folds, key=lambda k: np.mean(folds[k]))
    assert ranked[0] == (3, "a")
    # lag 3 wins two folds and loses two: within one standard error, the lower lag is taken
    assert C.lowest_lag_within_one_se(ranked, (3, "a"), lag, folds.get) == (2, "a")
    # lag 2's best refused by the stability guard: its next candidate is far off, lag 3 stays
    assert C.lowest_lag_within_one_se(ranked, (3, "a"), lag, folds.get, lambda k: k != (2, "a")) == (3, "a")
    # a higher lag better in every fold by more than the scatter is kept (N–P 4: lag 3 against lag 2)
    clear = {(3, "a"): [0.1129, 0.1089, 0.0348, 0.0358], (2, "a"): [0.1626, 0.1553, 0.0884, 0.0733]}
    assert C.lowest_lag_within_one_se(list(clear), (3, "a"), lag, clear.get) == (3, "a")
    # nothing below the best's lag: the best
    assert C.lowest_lag_within_one_se([(2, "a")], (2, "a"), lag, folds.get) == (2, "a")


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
