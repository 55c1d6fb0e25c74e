"""Simulation-error training of the backbone family (ident.simerror): the windowed simulation is
the identifier's own free run, its gradient through the recursion matches finite differences,
and on data from a known nonlinear system with saturation and output noise the training lowers
the free-run error of the one-step fit on a fresh record."""

import numpy as np
import pytest

from hnfn_auv.ident import identifier as I
from hnfn_auv.ident import simerror as S
from hnfn_auv.ident.from_logs import backbone_identifier


def _tank(u, rng, noise):
    """Two cascaded tanks (square-root outflows) whose upper tank overflows at 1.0: a hard
    saturation on the unmeasured state, a soft nonlinearity on the measured one."""
    x1 = x2 = 0.2
    y = np.empty(u.size)
    for k in range(u.size):
        y[k] = x2
        x1 = min(x1 + 0.25 * (u[k] - 0.6 * np.sqrt(max(x1, 0.0))), 1.0)
        x2 = x2 + 0.25 * (0.6 * np.sqrt(max(x1, 0.0)) - 0.5 * np.sqrt(max(x2, 0.0)))
    return y + noise * rng.standard_normal(u.size)


def _input(rng, n, hold=25):
    return np.repeat(rng.uniform(0.1, 0.95, n // hold + 1), hold)[:n]


@pytest.fixture(scope="module")
def records():
    rng = np.random.default_rng(3)
    u1, u2, uv = _input(rng, 1200), _input(rng, 400), _input(rng, 800)
    return [(u[:, None], _tank(u, rng, 0.01 if i < 2 else 0.0)[:, None]) for i, u in enumerate((u1, u2, uv))]


def _fitted(records, monkeypatch, gradient: bool):
    monkeypatch.setattr(I, "SIM_WINDOWS", ())
    monkeypatch.setattr(I, "GRADIENT_WINDOWS", (10, 40, None) if gradient else ())
    (u1, y1), (u2, y2), _ = records
    m = backbone_identifier(("u",), ("y",), 1.0, 2)
    return m.fit(u1, y1, None, u2, y2, None)


def _with_residual(records, monkeypatch):
    m = _fitted(records, monkeypatch, gradient=False)
    if not np.any(m.models_[0].weights_):  # make sure the gradient test covers the HNFN part too
        from hnfn_auv.hnfn import HNFNRegressor

        (u1, y1), _, _ = records
        X, y = m.regression_data(0, u1, y1, np.zeros((u1.shape[0], 0)))
        lin = m.lin_[0]
        m.models_[0] = HNFNRegressor(entropy_threshold=0.2, sigma_init=0.8, epochs=0, ridge=1e-2, de=None).fit(
            X, y - X @ lin[1:] - lin[0])
        m._pack()
    return m


def test_window_simulation_is_the_free_run_of_predict(records, monkeypatch):
    m = _with_residual(records, monkeypatch)
    (u, y) = records[2]
    P = m.predict(u, y, None, "free_run")
    Q, _ = S.free_run(m, u, y)
    np.testing.assert_allclose(Q[:, 0], P[m.max_lag + 1:, 0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("window", [10, None])
def test_gradient_through_the_recursion_matches_finite_differences(records, monkeypatch, window):
    m = _with_residual(records, monkeypatch)
    u, y = records[0]
    pb = S._Problem(m, [(u, y, np.zeros((u.shape[0], 0)))], window, [0])
    assert not pb.pure[0] and pb.n_par > pb.nlin[0]
    err, _ = _fd_errors(pb)
    assert np.max(err) < 1e-5


def _fd_errors(pb, h=1e-6):
    """Per parameter, the largest deviation of the Jacobian column from central finite
    differences of the simulated residuals (relative to the largest difference); and J."""
    th = pb.get()
    J = pb.run(True)[1][0]
    err = np.empty(pb.n_par)
    for i in range(pb.n_par):
        t = th.copy()
        t[i] += h
        pb.set(t)
        rp = pb.run(False)[0][0]
        t[i] -= 2 * h
        pb.set(t)
        rm = pb.run(False)[0][0]
        fd = (rp - rm) / (2 * h)
        err[i] = float(np.max(np.abs(fd - J[:, i])) / (np.max(np.abs(fd)) + 1e-9))
    pb.set(th)
    return err, J


@pytest.mark.parametrize("window", [10, None])
def test_antecedent_gradient_through_the_recursion_matches_finite_differences(records, monkeypatch, window):
    """With the antecedents in θ (centres, log-widths) the Jacobian through the recursion is the
    derivative of the simulated residuals too, block by block (consequents, centres, widths)."""
    m = _with_residual(records, monkeypatch)
    u, y = records[0]
    pb = S._Problem(m, [(u, y, np.zeros((u.shape[0], 0)))], window, [0], antecedents=True)
    R, nh = m.models_[0].centers_.shape
    assert pb.nant[0] == 2 * R * nh and pb.n_par == pb.nlin[0] + pb.nw[0] + 2 * R * nh
    np.testing.assert_allclose(np.exp(pb.get()[-R * nh:]), m.models_[0].sigmas_.ravel())
    err, J = _fd_errors(pb)
    a, b = pb.nlin[0], pb.nlin[0] + pb.nw[0]
    worst = {"lin": err[:a].max(), "W": err[a:b].max(), "c": err[b:b + R * nh].max(), "logsigma": err[b + R * nh:].max()}
    assert max(worst.values()) < 1e-5, worst
    # the antecedents do move the prediction (the test is not of a flat HNFN)
    assert np.max(np.abs(J[:, pb.nlin[0] + pb.nw[0]:])) > 1e-6


def test_simulation_error_training_lowers_the_free_run_error(records, monkeypatch):
    one_step = _fitted(records, monkeypatch, gradient=False)
    trained = _fitted(records, monkeypatch, gradient=True)
    kept = [k for k in trained.sim_training_["kept"] if k.get("method") == "gradient"]
    assert kept, trained.sim_training_
    u, y = records[2]
    L = max(one_step.max_lag, trained.max_lag) + 1

    def err(m):
        return float(np.sqrt(np.mean((m.predict(u, y, None, "free_run")[L:, 0] - y[L:, 0]) ** 2)))

    e0, e1 = err(one_step), err(trained)
    assert e1 < 0.8 * e0, (e0, e1)
    # the stability guard: the accepted free run is never held at the prediction clip
    assert S.free_run_clip_count(trained, [(u, y, np.zeros((u.shape[0], 0)))]) == 0


def test_no_admissible_structure_falls_back_to_arx_itself():
    """When no structure passes the set-2 rule, the model is the least-squares ARX of the chosen
    order: no residual and no simulation-error training that set 2 would have had to judge."""
    from hnfn_auv.ident.arx import ARXModel

    rng = np.random.default_rng(5)

    def arx3(u):
        y = np.zeros(u.size)
        for k in range(3, u.size):
            y[k] = 1.2 * y[k - 1] - 0.5 * y[k - 2] + 0.1 * y[k - 3] + 0.4 * u[k - 1] + 0.2 * u[k - 3]
        return y + 0.01 * rng.standard_normal(u.size)

    u1, u2 = _input(rng, 1500, 7) - 0.5, _input(rng, 600, 7) - 0.5
    y1, y2 = arx3(u1), arx3(u2)
    U1, Y1, U2, Y2 = u1[:, None], y1[:, None], u2[:, None], y2[:, None]
    arx = ARXModel.select(Y1, U1, Y2, U2)
    # only lag 1 is offered: it cannot reach the set-2 error of the ARX order chosen (3 or 4)
    model, tried = I.select_lags(lambda n: backbone_identifier(("u",), ("y",), 1.0, n), U1, Y1, None, U2, Y2, None,
                                 lags=(1,))
    assert "fallback" in tried and model.max_lag + 1 == arx.na
    assert not np.any(model.models_[0].weights_)
    P = model.predict(U2, Y2, None, "free_run")[arx.na:, 0]
    Q = arx.simulate(Y2, U2, "free_run")[arx.na:, 0]
    np.testing.assert_allclose(P, Q, rtol=1e-6, atol=1e-9 * np.std(y2))


def _one_step_residual_fit(records):
    """The backbone of lag 2 with a residual HNFN fitted to the one-step residual (no training)."""
    (u1, y1), _, _ = records
    m = backbone_identifier(("u",), ("y",), 1.0, 2)
    recs = m._records(u1, y1, None)
    m.fit(u1, y1, None)
    options = m.residual_options(recs)
    m.models_[0] = options[0][1]  # candidate 0 on the measured (one-step) regressors
    m._pack()
    assert np.any(m.models_[0].weights_)
    return m, recs


def _free_run_rmse(m, u, y):
    L = m.max_lag + 1
    return float(np.sqrt(np.mean((m.predict(u, y, None, "free_run")[L:, 0] - y[L:, 0]) ** 2)))


def test_training_schedule_lowers_the_free_run_error_of_a_one_step_fit(records):
    """The schedule of the cross-validated selection (windows growing to the free run) on the
    saturating two-tank system: the one-step fit is poor in free run on a fresh record, the
    trained model is far better there, every stage is reported and the guard never acted."""
    m, recs = _one_step_residual_fit(records)
    u, y = records[2]
    e0 = _free_run_rmse(m, u, y)
    stages = S.train_schedule(m, recs)
    e1 = _free_run_rmse(m, u, y)
    assert [s["window"] for s in stages] == [w if w else "free_run" for w, _ in S.TRAIN_STAGES]
    assert any(s["kept"] for s in stages)
    assert e1 < 0.7 * e0, (e0, e1)
    assert S.free_run_clip_count(m, [(u, y, np.zeros((u.shape[0], 0)))]) == 0
    # the trained parameters are the model's own (written back, and packed for the kernels)
    np.testing.assert_allclose(m.lin_[0][0], m._SF[0, 8])


def test_training_schedule_rejects_a_stage_whose_free_run_diverges_or_sticks(records, monkeypatch):
    """The stability guard: a stage that makes the free run hit the prediction clip (here a
    training step that turns the backbone unstable) is not kept; the model is restored exactly."""
    m, recs = _one_step_residual_fit(records)
    before = (m.lin_[0].copy(), m.models_[0].weights_.copy(), m._RF.copy())
    assert S.free_run_clip_count(m, recs) == 0

    def unstable(model, recs_, window, iterations, max_rows=None, subs=None, **kw):
        ro, N = model._SI[0, 4], model._SI[0, 1]
        model._RF[ro:ro + N, 2] = 0.0
        model._RF[ro + 1, 2] = 0.8  # ỹ(k) enters with 1 + 0.8: the free run grows until the clip holds it
        S._write_back(model)
        return {}

    monkeypatch.setattr(S, "train_simulation_error", unstable)
    stages = S.train_schedule(m, recs, stages=((None, 1),))
    assert stages[0]["kept"] is False and stages[0]["guard_free_run"] > 0
    np.testing.assert_array_equal(m.lin_[0], before[0])
    np.testing.assert_array_equal(m.models_[0].weights_, before[1])
    np.testing.assert_array_equal(m._RF, before[2])
    assert S.free_run_clip_count(m, recs) == 0


def test_antecedent_stages_lower_their_cost_within_the_bounds_and_keep_the_guard(records):
    """The antecedent stages after the schedule: every kept stage lowers the cost it trains (the
    windowed simulation error plus both ridges), the widths stay within [SIGMA_MIN, SIGMA_MAX] and
    the centres within the clip range, the antecedents do move, the guard never acts, and the
    HNFN object the candidate was built from (shared with other candidates) is not changed."""
    m, recs = _one_step_residual_fit(records)
    shared = m.models_[0]
    c_shared, s_shared = shared.centers_.copy(), shared.sigmas_.copy()
    import copy

    m.models_[0] = copy.deepcopy(shared)
    S.train_schedule(m, recs)
    c0, s0 = m.models_[0].centers_.copy(), m.models_[0].sigmas_.copy()
    stages = S.train_schedule(m, recs, S.ANTECEDENT_STAGES, antecedents=True)
    assert all(st["antecedents"] for st in stages) and any(st["kept"] for st in stages)
    for st in stages:
        if st["kept"] and st["cost"]:
            assert st["cost"]["y"]["cost_after"] <= st["cost"]["y"]["cost_before"]
    h = m.models_[0]
    assert np.all(h.sigmas_ >= S.SIGMA_MIN * (1 - 1e-12)) and np.all(h.sigmas_ <= S.SIGMA_MAX * (1 + 1e-12))
    assert np.all(np.abs(h.centers_) <= m.x_clip + 1e-12)
    assert not (np.allclose(h.centers_, c0) and np.allclose(h.sigmas_, s0))
    # packed and written back alike
    np.testing.assert_array_equal(m._sf[:h.sigmas_.size], h.sigmas_.ravel())
    assert S.free_run_clip_count(m, recs) == 0
    np.testing.assert_array_equal(shared.centers_, c_shared)
    np.testing.assert_array_equal(shared.sigmas_, s_shared)


def test_free_run_stage_of_a_long_record_is_trained_on_capped_windows(records, monkeypatch):
    """``free_run_rows``: on records longer than the cap the free-run stage simulates windows of
    FREE_RUN_WINDOW samples, about the cap in rows (the guard still runs the whole free run)."""
    m, recs = _one_step_residual_fit(records)
    seen = []
    real = S.train_simulation_error

    def spy(model, recs_, window, iterations, max_rows=None, **kw):
        pb = S._Problem(model, recs_, window, [0], max_rows)
        seen.append((window, sum(p[4].shape[0] for p in pb.plans)))
        return real(model, recs_, window, iterations, max_rows=max_rows, **kw)

    monkeypatch.setattr(S, "FREE_RUN_WINDOW", 100)
    monkeypatch.setattr(S, "train_simulation_error", spy)
    stages = S.train_schedule(m, recs, ((None, 2),), free_run_rows=300)
    assert stages[0]["rows_capped"] == 300
    assert seen[0][0] == 100 and 200 <= seen[0][1] <= 400, seen
    seen.clear()
    stages = S.train_schedule(m, recs, ((None, 2),), free_run_rows=10_000)  # under the cap: the whole free run
    assert "rows_capped" not in stages[0] and seen[0][0] is None


def test_antecedent_variant_competes_in_the_cv_and_is_never_worse_than_without(monkeypatch):
    """The cross-validated selection offers the antecedent stages as a variant of its best trained
    candidates with a residual (continued from their schedule-trained fold models): the other
    candidates' CV scores are exactly those of the selection without the variant, and the chosen
    candidate's CV score is never worse than without it (lower only if the variant is chosen)."""
    from hnfn_auv.ident import crossval as C

    rng = np.random.default_rng(2)
    u = _input(rng, 800, 9) * 2.0 - 1.0
    y = np.zeros(u.size)
    for k in range(u.size - 1):
        y[k + 1] = 0.7 * y[k] + np.tanh(2.0 * u[k])
    y = (y + 0.02 * rng.standard_normal(u.size))[:, None]

    def run(top):
        monkeypatch.setattr(C, "CV_ANT_TOP", top)
        monkeypatch.setattr(C, "CV_ANT_PER_LAG", min(top, C.CV_ANT_PER_LAG))  # run(0): no antecedent stages at all
        def make(n):
            m = backbone_identifier(("u",), ("y",), 1.0, n, hnfn={"max_rules": 3})
            m.hnfn_candidates = list(m.hnfn_candidates)[:2]  # a smaller search: the test's time
            return m

        return C.select_cv(make, [u[:600, None]], [y[:600]], [u[600:, None]], [y[600:]], lags=(1,))

    top = C.CV_ANT_TOP
    m1, t1 = run(top)
    m0, t0 = run(0)
    ant = [k for k in t1 if "+antecedents" in k]  # the variants and their continued forms (crossval.CONTINUED)
    assert 1 <= len([k for k in ant if k.endswith("+antecedents")]) <= top and not any("+antecedents" in k for k in t0)
    assert set(t1) - set(ant) == set(t0)
    for k in t0:
        assert t1[k]["fold_scores"] == t0[k]["fold_scores"], k
    s1, s0 = m1.selection_["cv_score_chosen"], m0.selection_["cv_score_chosen"]
    assert s1 <= s0
    if "+antecedents" in m1.selection_["chosen"]:
        assert s1 < s0 and m1.sim_training_["kept"][-1]["antecedents"]
    else:
        assert s1 == s0 and m1.selection_["chosen"] == m0.selection_["chosen"]
