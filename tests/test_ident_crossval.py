"""Blocked cross-validation, the selection rule of the log identifier (``ident/crossval.py``):
folds inside record boundaries, fold fits on separate pieces, and a synthetic case where the
single hold-out of data set 2 picks wrongly and the cross-validation picks right."""

from __future__ import annotations

import numpy as np

from hnfn_auv.ident import identifier as I
from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.crossval import CV_MIN_PIECE, blocked_folds, select_cv
from hnfn_auv.ident.from_logs import backbone_identifier


def _aprbs(rng, n, amp, hold=(3, 15)):
    out = np.empty(n)
    k = 0
    while k < n:
        h = int(rng.integers(*hold))
        out[k:k + h] = rng.uniform(-amp, amp)
        k += h
    return out


def test_blocked_folds_respect_record_boundaries():
    n1s, n2s = [600, 300], [200, 100]
    folds = blocked_folds(n1s, n2s, 4)
    assert len(folds) == 4
    for r, (n1, n2) in enumerate(zip(n1s, n2s)):
        held = sorted((a, b) for f in folds for rr, a, b in f["held"] if rr == r)
        # the held blocks tile the estimation record; set 1 in 3 equal blocks, set 2 the last one
        assert held[0][0] == 0 and held[-1][1] == n1 + n2
        assert all(b0 == a1 for (_, b0), (a1, _) in zip(held, held[1:]))
        assert held[-1] == (n1, n1 + n2) and [b - a for a, b in held[:3]] == [n1 // 3] * 3
    for f in folds:
        for r, a, b in f["train"]:
            assert 0 <= a < b <= n1s[r] + n2s[r] and b - a >= CV_MIN_PIECE
            # no training piece overlaps a held block of its own record
            assert all(b <= ha or a >= hb for hr, ha, hb in f["held"] if hr == r)
    # the last fold is the split "fit on set 1, score on set 2"
    assert folds[-1]["train"] == [(0, 0, 600), (1, 0, 300)]
    assert folds[-1]["held"] == [(0, 600, 800), (1, 300, 400)]
    # a middle fold trains on two pieces of each record: before and after its held block
    assert folds[1]["train"] == [(0, 0, 200), (0, 400, 800), (1, 0, 100), (1, 200, 400)]


def _linear(n, rng):
    u = _aprbs(rng, n, 1.0)
    y = np.zeros(n)
    for k in range(1, n - 1):
        y[k + 1] = 1.2 * y[k] - 0.5 * y[k - 1] + 0.3 * u[k]
    return u[:, None], (y + 0.002 * rng.standard_normal(n))[:, None]


def test_fold_fits_use_separate_pieces_never_joined(monkeypatch):
    rng = np.random.default_rng(0)
    (ua, ya), (ub, yb) = _linear(400, rng), _linear(320, rng)
    U1, Y1, U2, Y2 = [ua[:300], ub[:240]], [ya[:300], yb[:240]], [ua[300:], ub[240:]], [ya[300:], yb[240:]]
    calls = []
    fit = I.CoupledIdentifier.fit

    def spy(self, U1_, Y1_, A1=None, U2_=None, Y2_=None, A2=None, progress=None):
        calls.append(([len(u) for u in U1_], [float(y[0, 0]) for y in Y1_], U2_ is None))
        return fit(self, U1_, Y1_, A1, U2_, Y2_, A2, progress)

    monkeypatch.setattr(I.CoupledIdentifier, "fit", spy)
    model, tried = select_cv(lambda n: backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 2}), U1, Y1, U2, Y2, lags=(2,))
    folds = blocked_folds([300, 240], [100, 80], 4)
    # four fold fits and the final refit; no fit ever sees a hold-out
    assert len(calls) == 5 and all(no_set2 for _, _, no_set2 in calls)
    Ye = [np.vstack([ya]), np.vstack([yb])]
    for (lens, first, _), f in zip(calls, folds):
        assert lens == [b - a for _, a, b in f["train"]]  # one record per piece, never joined
        assert first == [float(Ye[r][a, 0]) for r, a, _ in f["train"]]
    # the final refit: the whole estimation record of each experiment (sets 1 + 2), never joined
    assert calls[-1][0] == [400, 320] and calls[-1][1] == [float(ya[0, 0]), float(yb[0, 0])]
    assert model.arx_reference_["fitted_on"] == "estimation"
    # the model returned is ARX(2, 2) fitted on those records (no residual on a linear system)
    arx = ARXModel(2, 2).fit([ya, yb], [ua, ub])
    assert model.selected_ == {"y": -1}
    P, Q = model.predict(ua, ya), arx.simulate(ya, ua)
    assert np.sqrt(np.mean((P[4:] - ya[4:]) ** 2)) <= 1.02 * np.sqrt(np.mean((Q[4:] - ya[4:]) ** 2))
    assert model.selection_["rule"] == "blocked cross-validation" and model.selection_["folds"] == 4
    # without the refit the model is the last fold's: fitted on set 1 exactly
    calls.clear()
    m1, _ = select_cv(lambda n: backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 2}), U1, Y1, U2, Y2, lags=(2,),
                      refit=False)
    assert len(calls) == 4 and m1.arx_reference_["fitted_on"] == "set1"
    P1, Q1 = m1.predict(ua, ya), ARXModel(2, 2).fit(Y1, U1).simulate(ya, ua)
    assert np.sqrt(np.mean((P1[4:] - ya[4:]) ** 2)) <= 1.02 * np.sqrt(np.mean((Q1[4:] - ya[4:]) ** 2))


def _saturating(u, rng, noise):
    y = np.zeros(len(u))
    for k in range(len(u) - 1):
        y[k + 1] = 0.7 * y[k] + np.tanh(2.0 * u[k])
    return (y + noise * rng.standard_normal(len(u)))[:, None]


def test_cv_picks_right_where_the_single_holdout_falls_back_to_arx():
    """A saturating system; the last block of the estimation record (data set 2) has its input at
    rest, so it shows nothing of the nonlinearity: the single hold-out keeps ARX, the blocked
    cross-validation sees the saturation in the other blocks and keeps a residual HNFN, which is
    several times better than ARX on a validation record that moves."""
    rng = np.random.default_rng(1)
    n1, n2 = 750, 250
    u = np.concatenate([_aprbs(rng, n1, 1.5), np.zeros(n2)])
    y = _saturating(u, rng, 0.02)
    uv = _aprbs(rng, 800, 1.5)
    yv = _saturating(uv, rng, 0.0)
    U1, Y1, U2, Y2 = [u[:n1, None]], [y[:n1]], [u[n1:, None]], [y[n1:]]

    def make(n):
        return backbone_identifier(("u",), ("y",), 1.0, n)

    hold, _ = I.select_lags(make, U1, Y1, None, U2, Y2, None)
    cv, _ = select_cv(make, U1, Y1, U2, Y2)
    arx = ARXModel.select(Y1, U1, Y2, U2)

    def err(P):
        return float(np.sqrt(np.mean((P[5:] - yv[5:]) ** 2)))

    e_hold, e_cv, e_arx = err(hold.predict(uv[:, None], yv)), err(cv.predict(uv[:, None], yv)), err(arx.simulate(yv, uv[:, None]))
    assert hold.selected_ == {} and abs(e_hold - e_arx) <= 1e-6 * e_arx  # the hold-out fell back to ARX
    assert cv.selected_["y"] >= 0  # a residual HNFN was kept
    assert e_cv < 0.2 * e_arx, (e_cv, e_arx)
    # the CV form of "never worse than ARX": the chosen candidate's held-block errors
    sel = cv.selection_
    assert sel["cv_nrmse_chosen"]["y"] <= sel["cv_nrmse_arx"]["y"] * 1.01


def test_common_start_scores_every_lag_from_the_same_measured_history():
    """``n_initial``: a lag-2 model fed the first 4 measured samples predicts samples 2, 3 one step
    ahead, then runs free from sample 4; the identifier's pure backbone equals ARX(2, 2) under
    the same start, and ``holdout_errors`` scores only the samples from the common start on."""
    rng = np.random.default_rng(3)
    u, y = _linear(300, rng)
    m = backbone_identifier(("u",), ("y",), 1.0, 2)
    m.fit(u[:200], y[:200])
    arx = ARXModel(2, 2).fit(y[:200], u[:200])
    P = m.predict(u[200:], y[200:], None, "free_run", n_initial=4)
    Q = arx.simulate(y[200:], u[200:], "free_run", n_initial=4)
    np.testing.assert_allclose(P[2:], Q[2:], rtol=0, atol=1e-7)  # the same least squares (increment form)
    one = m.predict(u[200:], y[200:], None, "one_step")
    np.testing.assert_allclose(P[2:5], one[2:5], rtol=0, atol=1e-12)  # measured history up to sample 3
    y_alt = y[200:].copy()
    y_alt[4:] += 1.0  # measurements after the start do not enter the free run
    np.testing.assert_allclose(m.predict(u[200:], y_alt, None, "free_run", n_initial=4)[4:], P[4:], rtol=0, atol=1e-12)
    assert not np.allclose(m.predict(u[200:], y[200:], None, "free_run")[3:5], P[3:5], atol=1e-6)  # own start: 2 samples
    e = m.holdout_errors(u[200:], y[200:], None, "free_run", scale=[0.5], n_initial=4)
    assert e[0] == np.sqrt(np.mean(((P[4:, 0] - y[204:, 0]) / 0.5) ** 2))


def test_never_worse_than_arx_on_every_output_in_every_fold():
    """The admissibility bookkeeping of the rule: a candidate is admissible exactly when its
    held-block error is within 1 % of the CV-chosen ARX's in every fold (and finite); the ARX
    reference is the lowest order within one standard error of the best ARX order."""
    rng = np.random.default_rng(1)
    u = _aprbs(rng, 1000, 1.5)
    y = _saturating(u, rng, 0.02)
    model, tried = select_cv(lambda n: backbone_identifier(("u",), ("y",), 1.0, n), [u[:750, None]], [y[:750]],
                             [u[750:, None]], [y[750:]], lags=(1, 2, 3))
    ref = model.arx_reference_
    E_ref = np.array(tried[f"lag {ref['lag']} [none]"]["fold_nrmse"])
    for row in tried.values():
        E = np.array(row["fold_nrmse"])
        assert row["admissible"] == bool(np.all(np.isfinite(E)) and np.all(E <= E_ref * (1 + I.SELECTION_TOLERANCE) + 1e-15))
    assert tried[f"lag {ref['lag']} [none]"]["admissible"]
    chosen = tried[model.selection_["chosen"]]
    assert chosen["admissible"] and chosen["cv_score"] == min(r["cv_score"] for r in tried.values() if r["admissible"])
    # the ARX order: 1-SE rule toward the lower order on the pure backbones' fold scores
    pure = {int(k.split()[1]): np.array(r["fold_scores"]) for k, r in tried.items() if k.endswith("[none]")}
    best = min(pure, key=lambda k: pure[k].mean())
    within = [k for k in pure if (pure[k] - pure[best]).mean() <= (pure[k] - pure[best]).std(ddof=1) / 2 + 1e-15]
    assert ref["na"] == ref["nb"] == min(within)
