"""The admissibility of the blocked cross-validation (``crossval.admissible_errors``): within 1 %
of the ARX reference in every fold and on every output. A paired per-output test over the folds
was measured instead on 2026-12-16 and not kept (docs/benchmarks.md); these tests pin the rule
kept, including the cost of that choice (one fold vetoes a candidate that wins on average)."""

from __future__ import annotations

import numpy as np
import pytest

from hnfn_auv.ident.crossval import admissible_errors, select_cv, vetoes
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.from_logs import backbone_identifier
from hnfn_auv.ident.identifier import SELECTION_TOLERANCE

REF = np.array([[0.50, 0.40], [0.30, 0.20], [0.45, 0.35], [0.60, 0.25]])  # folds x outputs


def test_within_the_tolerance_in_every_fold_and_output():
    assert admissible_errors(REF, REF)  # the reference itself: the worst case is ARX
    E = REF * np.array([[0.5, 1.0], [0.6, 1.009], [0.5, 0.99], [0.7, 1.0]])
    assert admissible_errors(E, REF)
    E = REF.copy()
    E[2, 0] = np.nan  # a diverged free run in one fold
    assert not admissible_errors(E, REF)


def test_a_candidate_that_loses_one_output_on_average_is_refused():
    # a large win on output 0, output 1 worse by 1.5-2.5 % in every fold
    E = REF * np.array([[0.5, 1.02], [0.5, 1.015], [0.5, 1.025], [0.5, 1.02]])
    assert not admissible_errors(E, REF)


def test_one_fold_over_the_tolerance_vetoes_however_good_the_mean():
    """The cost of the guarantee, kept on purpose: the KVLCC2 zig-zag pattern (v better in every
    fold, r 3.5 % worse in one) is refused; admitted by the paired test it lost r on validation."""
    E = REF * np.array([[0.62, 0.965], [0.70, 0.97], [0.66, 1.035], [0.64, 0.958]])
    assert not admissible_errors(E, REF)
    E[2, 1] = REF[2, 1] * (1.0 + SELECTION_TOLERANCE)
    assert admissible_errors(E, REF)


def _system(n, seed, noise):
    """Two outputs: a with a |a|a term, b linear in a and d (its error follows a's model)."""
    rng = np.random.default_rng(seed)
    U = np.repeat(rng.uniform(-1, 1, n // 15 + 1), 15)[:n, None]
    Y = np.zeros((n, 2))
    for k in range(n - 1):
        Y[k + 1, 0] = 0.8 * Y[k, 0] + 0.3 * U[k, 0] - 0.4 * Y[k, 0] * abs(Y[k, 0])
        Y[k + 1, 1] = 0.6 * Y[k, 1] + 0.2 * Y[k, 0] + 0.1 * U[k, 0]
    return U, Y + noise * rng.standard_normal(Y.shape)


def _no_residual(m):
    m.hnfn_candidates = []  # the product backbones alone: keeps the test fast
    return m


def test_select_cv_chooses_among_the_every_fold_admissible_only():
    names = ("a", "b")
    U, Y = _system(600, 1, 0.05)
    make = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n))  # noqa: E731
    prod = lambda n: _no_residual(backbone_identifier(("d",), names, 1.0, n, products=product_pool(names)))  # noqa: E731
    model, tried = select_cv(make, [U[:450]], [Y[:450]], [U[450:]], [Y[450:]], lags=(1,), products=prod)
    ref = np.array(tried["lag 1 [none,none]"]["fold_nrmse"])
    ch = tried[model.selection_["chosen"]]
    assert model.selection_["chosen"].startswith("lag 1 products")
    for r in tried.values():  # the bookkeeping, by hand
        F = np.array(r["fold_nrmse"])
        assert r["admissible"] == bool(np.all(np.isfinite(F)) and np.all(F <= (1 + SELECTION_TOLERANCE) * ref + 1e-15))
    assert ch["cv_score"] == min(r["cv_score"] for r in tried.values() if r["admissible"])
    # this record has candidates that win clearly on average (CV > 8 % below ARX's) with b more
    # than 1 % worse in one fold: refused
    arx_cv = tried["lag 1 [none,none]"]["cv_score"]
    vetoed = [r for r in tried.values() if not r["admissible"] and r["cv_score"] < 0.92 * arx_cv]
    assert vetoed and all(np.max(np.array(r["fold_nrmse"]) / ref) > 1 + SELECTION_TOLERANCE for r in vetoed)
    # what was refused is reported (selection_["vetoed"]): consistent with the CV record (here the
    # chosen candidate's CV score is below every refused one's, so nothing is listed)
    ve = model.selection_["vetoed"]
    beat = [k for k, r in tried.items() if not r["admissible"] and not r.get("unstable") and r["cv_score"] < ch["cv_score"]]
    assert (ve["best"] is None) == (not beat)
    if not beat:
        assert all(v is None for v in ve["per_output"].values())
    else:
        assert ve["best"]["candidate"] == min(beat, key=lambda k: tried[k]["cv_score"])


def test_vetoes_name_the_fold_and_output_of_the_refusal():
    """``vetoes`` by hand: three outputs, four folds; candidates keyed (structure, combo, training)."""
    ref = np.array([[0.5, 0.4, 0.3], [0.3, 0.2, 0.2], [0.45, 0.35, 0.2], [0.6, 0.25, 0.3]])
    E = {("L", (0, 0, 0), 0): ref,  # the reference (chosen)
         ("L", (2, 0, 0), 0): ref * [[1.57, 0.8, 1.0], [0.5, 1.0, 1.0], [0.8, 1.0, 1.0], [1.0, 1.0, 1.0]],  # u alone, fold 0 vetoes
         ("L", (0, 3, 0), 0): ref * [[0.9, 0.5, 1.0], [1.0, 1.2, 1.0], [1.0, 0.9, 1.04], [1.0, 0.8, 1.0]],  # v alone, fold 1 on v
         ("L", (0, 0, 1), 2): ref * [[1.52, 1.0, 0.7], [1.0, 0.7, 0.9], [1.0, 1.0, 0.8], [1.0, 1.0, 0.9]],  # r, trained: not "alone"
         ("L", (0, 1, 1), 0): ref * [[1.0, np.inf, 0.5], [1.0, 0.5, 0.5], [1.0, 0.5, 0.5], [1.0, 0.5, 0.5]],  # diverged in fold 0
         ("L", (1, 0, 0), 0): ref * 1.005}  # admissible (within 1 %)
    score = {("L", (0, 0, 0), 0): 0.40, ("L", (2, 0, 0), 0): 0.37, ("L", (0, 3, 0), 0): 0.35, ("L", (0, 0, 1), 2): 0.36,
             ("L", (0, 1, 1), 0): 0.30, ("L", (1, 0, 0), 0): 0.399}
    adm = {("L", (0, 0, 0), 0), ("L", (1, 0, 0), 0)}
    ve = vetoes(E, score, adm, ref, ("L", (0, 0, 0), 0), lambda k: str(k), ("u", "v", "r"))
    assert ve["best"]["candidate"] == str(("L", (0, 1, 1), 0)) and ve["best"]["diverged"] and ve["best"]["ratio_to_arx"] is None
    assert (ve["best"]["fold"], ve["best"]["output"]) == (0, "v")
    u, v, r = (ve["per_output"][n] for n in ("u", "v", "r"))
    assert (u["fold"], u["output"], u["ratio_to_arx"]) == (0, "u", pytest.approx(1.57))
    assert (v["fold"], v["output"], v["ratio_to_arx"]) == (1, "v", pytest.approx(1.2))
    assert v["fold_max_ratio"] == pytest.approx([1.0, 1.2, 1.04, 1.0])
    assert r is None  # the r candidate is trained (moves every backbone), the diverged one changes v and r
    # nothing listed when the chosen candidate has the lowest score
    assert vetoes(E, score, adm, ref, ("L", (0, 1, 1), 0), str, ("u", "v", "r")) == {"best": None, "per_output": dict.fromkeys("uvr")}
