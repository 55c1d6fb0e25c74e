"""Candidates shrunk toward the linear model (``crossval.SHRINK``): per sub-model the backbone
blended with the pure backbone's, θ = θ_ARX + α (θ − θ_ARX), and the residual HNFN scaled by α.
α = 0 is the linear model and α = 1 the candidate, exactly; in between the one-step map is the
convex blend of the two; the input derivative against central differences; persistence (the
model class is unchanged: no new field); and the cross-validated search (refused candidates of
the reference's structure only, every shrunk form scored on the held blocks, the choice among the
admissible ones)."""

import numpy as np
import pytest

from hnfn_auv.ident import crossval as C
from hnfn_auv.ident.crossval import select_cv
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.identifier import SELECTION_TOLERANCE, CoupledIdentifier
from test_ident_admissibility import _no_residual
from test_ident_admissibility import _system as _two_outputs  # a with |a|a, b linear: products win on average, lose b in a fold
from test_ident_continuation import _system  # y(k+1) = 0.6 y + tanh(2u) + 0.3u²


@pytest.fixture(scope="module")
def pair():
    """(candidate, reference): a lag-1 backbone with a one-step residual HNFN whose backbone was
    also moved (as a simulation-error training moves it), and the pure least-squares backbone."""
    rng = np.random.default_rng(5)
    u, y = _system(1500, rng)
    ref = backbone_identifier(("u",), ("y",), 1.0, 1)
    ref.fit(u, y, None)
    ref._pack()
    cand = ref.copy()
    cand.models_[0] = cand.residual_options(cand._records(u, y, None))[0][1]
    cand.lin_[0] = cand.lin_[0] * np.linspace(0.9, 1.1, cand.lin_[0].size) + 0.01
    cand._pack()
    assert np.any(cand.models_[0].weights_) and not np.array_equal(cand.lin_[0], ref.lin_[0])
    return cand, ref, u[:300], y[:300]


def test_alpha_zero_is_the_linear_model_and_one_the_candidate(pair):
    cand, ref, u, y = pair
    free = lambda m: m.predict(u, y, None, "free_run")  # noqa: E731
    s0 = C._shrunk_copy(cand, ref.lin_, [0.0])
    s1 = C._shrunk_copy(cand, ref.lin_, [1.0])
    assert np.array_equal(free(s0), free(ref), equal_nan=True)
    assert np.array_equal(free(s1), free(cand), equal_nan=True)
    assert not np.allclose(free(cand)[1:], free(ref)[1:])  # the test would see a no-op
    # the candidate itself is not changed by its shrunk copies
    assert np.array_equal(free(cand), free(C._shrunk_copy(cand, ref.lin_, [1.0])), equal_nan=True)


@pytest.mark.parametrize("a", [0.25, 0.5, 0.75])
def test_the_one_step_map_is_the_blend_of_the_two(pair, a):
    cand, ref, u, y = pair
    s = C._shrunk_copy(cand, ref.lin_, [a])
    for k in range(5, 300, 37):  # inside the training range: no clip acts
        p = lambda m: float(m.predict_one(u[k], y[k])[0])  # noqa: E731
        assert p(s) == pytest.approx(p(ref) + a * (p(cand) - p(ref)), rel=1e-10, abs=1e-12)


def test_input_derivative_of_a_shrunk_model_matches_finite_differences(pair):
    cand, ref, u, y = pair
    s = C._shrunk_copy(cand, ref.lin_, [0.5])
    u0, y0 = np.array([0.3]), np.array([0.4])
    h = 1e-6
    fd = (s.predict_one(u0 + h, y0)[0] - s.predict_one(u0 - h, y0)[0]) / (2 * h)
    an = s.sensitivity_at(u0, y0)[0, 0]
    assert an == pytest.approx(fd, rel=1e-5)
    # and it is the blend of the two models' derivatives
    assert an == pytest.approx(ref.sensitivity_at(u0, y0)[0, 0] + 0.5 * (cand.sensitivity_at(u0, y0)[0, 0]
                                                                        - ref.sensitivity_at(u0, y0)[0, 0]), rel=1e-9)


def test_a_shrunk_model_saves_and_loads_in_the_same_format(pair):
    cand, ref, u, y = pair
    s = C._shrunk_copy(cand, ref.lin_, [0.25])
    d = s.to_dict()
    assert d["format_version"] == cand.to_dict()["format_version"]  # no new field: a reader of the family reads it
    back = CoupledIdentifier.from_dict(d)
    assert np.array_equal(back.predict(u, y, None, "free_run"), s.predict(u, y, None, "free_run"), equal_nan=True)


def test_shrink_codes_round_trip():
    for g in ([0, 0, 0], [1, 0, 4], [4, 4, 4], [2, 3, 1]):
        code = C._shrink_code_of(g)
        assert list(C._shrink_alphas(code, 3)) == [C.SHRINK_ALPHAS[v] for v in g]
        kind = C.SHRINK * code + C.HELD + C.CONTINUED + C.SCHEDULE
        assert C._shrink_code(kind) == code and C._base_kind(kind) == C.HELD + C.CONTINUED + C.SCHEDULE
        assert C._is_continued(kind) and C._is_held(kind) == bool(True)
    assert not C._is_held(C.SHRINK * 7 + C.SCHEDULE) and not C._is_continued(C.SHRINK * 7)


def test_select_cv_offers_the_refused_candidates_shrunk():
    """A record whose product candidates win clearly on average and lose b by more than 1 % in a
    fold (test_ident_admissibility; as fitted, ``train=False``): they compete shrunk too, and the
    choice is the admissible candidate with the lowest CV score among all forms (here a shrunk one)."""
    names = ("a", "b")
    U, Y = _two_outputs(600, 1, 0.05)
    make = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n, products=product_pool(names)))  # noqa: E731
    model, tried = select_cv(make, [U[:450]], [Y[:450]], [U[450:]], [Y[450:]], lags=(1,), products=prod, train=False)
    ref = np.array(tried["lag 1 [none,none]"]["fold_nrmse"])
    shrunk = {k: r for k, r in tried.items() if "+shrunk" in k}
    assert shrunk
    best_plain = min(r["cv_score"] for k, r in tried.items() if r["admissible"] and "+shrunk" not in k)
    for k, r in shrunk.items():
        base = tried[k.split(" +shrunk")[0]]
        # only refused candidates that beat the best admissible one in CV are shrunk
        assert not base["admissible"] and base["cv_score"] < best_plain
        # ... and lose to the reference by at most CV_SHRINK_BOUND in every fold and output as they are
        assert np.all(np.array(base["fold_nrmse"]) <= (1 + C.CV_SHRINK_BOUND) * ref + 1e-15)
        F = np.array(r["fold_nrmse"])
        assert r["admissible"] == bool(np.all(np.isfinite(F)) and np.all(F <= (1 + SELECTION_TOLERANCE) * ref + 1e-15))
        assert not np.array_equal(F, np.array(base["fold_nrmse"]))  # a shrunk form is another model
    assert tried[model.selection_["chosen"]]["cv_score"] == min(r["cv_score"] for r in tried.values() if r["admissible"])
    assert "+shrunk" in model.selection_["chosen"]  # on this record the refused products pass every fold shrunk
    lab = model.selection_["chosen"].split("+shrunk α ")[1]
    alphas = [model.selection_["shrink"][n] for n in names]
    assert alphas == [float(x) for x in lab.split("/")] and 0.0 < min(alphas) < 1.0
    unshrunk = tried[model.selection_["chosen"].split(" +shrunk")[0]]
    assert tried[model.selection_["chosen"]]["cv_score"] > unshrunk["cv_score"]  # (the unshrunk one wins on average, refused)
    # without the offer: no shrunk form, the choice among the others
    try:
        C.CV_SHRINK = False
        _, tried0 = select_cv(make, [U[:450]], [Y[:450]], [U[450:]], [Y[450:]], lags=(1,), products=prod, train=False)
    finally:
        C.CV_SHRINK = True
    assert not any("+shrunk" in k for k in tried0)
    assert {k: r["cv_score"] for k, r in tried0.items()} == {k: r["cv_score"] for k, r in tried.items() if "+shrunk" not in k}


def test_a_candidate_beyond_the_shrink_bound_is_not_shrunk(monkeypatch):
    """``CV_SHRINK_BOUND``: a refused candidate whose worst fold-and-output ratio to the reference
    (as it is) exceeds 1 + the bound is not offered shrunk; the others still are, and every
    unshrunk candidate's scores are unchanged."""
    names = ("a", "b")
    U, Y = _two_outputs(600, 1, 0.05)
    make = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n, products=product_pool(names)))  # noqa: E731
    run = lambda: select_cv(make, [U[:450]], [Y[:450]], [U[450:]], [Y[450:]], lags=(1,), products=prod, train=False)  # noqa: E731
    model, tried = run()
    ref = np.array(tried["lag 1 [none,none]"]["fold_nrmse"])
    worst = {k.split(" +shrunk")[0]: float(np.max(np.array(tried[k.split(" +shrunk")[0]]["fold_nrmse"]) / ref))
             for k in tried if "+shrunk" in k}
    chosen_base = model.selection_["chosen"].split(" +shrunk")[0]
    assert chosen_base in worst and worst[chosen_base] > 1 + SELECTION_TOLERANCE
    bound = worst[chosen_base] - 1 - 1e-6  # just below the chosen candidate's worst loss
    monkeypatch.setattr(C, "CV_SHRINK_BOUND", bound)
    model2, tried2 = run()
    bases2 = {k.split(" +shrunk")[0] for k in tried2 if "+shrunk" in k}
    assert chosen_base not in bases2 and model2.selection_["chosen"].split(" +shrunk")[0] != chosen_base
    assert all(worst[b] <= 1 + bound + 1e-12 for b in bases2)
    assert {k: r["cv_score"] for k, r in tried2.items() if "+shrunk" not in k} == \
        {k: r["cv_score"] for k, r in tried.items() if "+shrunk" not in k}
