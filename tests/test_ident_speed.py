"""The speed work on the paper's identification changes no result.

- prediction runs skip the zero-coefficient backbone-only terms (``CoupledIdentifier._prediction_layout``):
  the same predictions bit for bit in every mode, on-line adaptation included;
- ``_pack`` builds the regressor tables per sub-model: the same arrays as one row per regressor;
- ``identify_paper`` fits on several processes: the same models and numbers as in one process, and
  the same as main computed before this work (``tests/data/ident_speed_reference.json``, written by
  ``tests/data/make_ident_speed_reference.py`` at commit 5c8d8f2): a product-family fit of the
  six-sub-model identifier and the quick ``identify_paper``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REF = Path(__file__).with_name("data") / "ident_speed_reference.json"


def small_product_fit():
    """The six-sub-model identifier fitted with its product family on short records (lags 1, 2)."""
    from hnfn_auv.ident.auv import fit_auv_identifier, simulate_auv_record
    from hnfn_auv.ident.excitation import ExcitationSpec, paper_excitation
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    spec = ExcitationSpec(dt=0.1, duration=40.0)
    recs = {k: simulate_auv_record(veh, tau, 0.1, seed=i + 1) for i, (k, (_, tau)) in enumerate(paper_excitation(3, spec).items())}
    return fit_auv_identifier("paper", recs["set1"], recs["set2"], 0.1, lags=(1, 2), hnfn={"epochs": 5, "de": None}), recs


def quick_paper_numbers(res) -> dict:
    return {"by_input_set": res.by_input_set, "frozen": res.frozen, "n_rules": res.n_rules, "n_rules_noise": res.n_rules_noise}


@pytest.fixture(scope="module")
def product_fit():
    return small_product_fit()


def test_product_fit_equals_main(product_fit):
    model, _ = product_fit
    ref = json.loads(REF.read_text())["product_fit"]
    assert json.loads(json.dumps(model.to_dict())) == ref
    assert "products" in model.selection_["chosen"]  # the product family won: its pruned free runs decided


def test_pruned_prediction_bitwise(product_fit, monkeypatch):
    from hnfn_auv.ident import identifier as I
    from hnfn_auv.ident.auv import aux_of

    model, recs = product_fit
    m = model.copy()
    # give every sub-model one more product coefficient by hand (a term the kernel must read) and
    # leave the others at 0 (terms it may skip)
    for j in range(len(m.submodels)):
        prod = np.flatnonzero(m._product_mask(j))
        zero = [q for q in prod if m.lin_[j][1 + q] == 0.0]
        m.lin_[j][1 + zero[len(zero) // 2]] = 1e-3
    m._pack()
    SI, RI, _ = m._prediction_layout()
    assert RI.shape[0] < m._RI.shape[0] and np.all(SI[:, 1] < m._SI[:, 1])
    rec = recs["validation"]
    A = aux_of(m, rec)
    out = {}
    for prune in (True, False):
        monkeypatch.setattr(I, "PRUNE_PREDICTION", prune)
        out[prune] = [m.predict(rec.tau, rec.nu_meas, A, mode, 3) for mode in ("one_step", "sspm", "free_run")]
        P, adapted = m.run_online(rec.tau, rec.nu_meas, A, "sspm", 3)
        out[prune] += [P, adapted._wf]
    for a, b in zip(out[True], out[False]):
        assert np.array_equal(a, b, equal_nan=True)
    assert np.isfinite(out[True][2][1:]).all()


def test_pack_tables_per_regressor(product_fit):
    model, _ = product_fit
    RI, RF = [], []
    for j, (sm, h) in enumerate(zip(model.submodels, model.models_)):
        N, nh = len(sm.regressors), model.n_hnfn_[j]
        n_lin_only = N - nh - model.prod_range_[j].shape[0]
        xo = np.concatenate([np.ravel(h.x_offset_), np.zeros(n_lin_only), model.prod_range_[j][:, 0]])
        xs = np.concatenate([np.ravel(h.x_scale_), np.ones(n_lin_only), model.prod_range_[j][:, 1]])
        for q, reg in enumerate(model._regs[j]):
            RI.append(reg)
            RF.append((xo[q], xs[q], model.lin_[j][1 + q]))
    assert model._RI.dtype == np.int64 and model._RI.flags.c_contiguous and model._RF.flags.c_contiguous
    assert np.array_equal(model._RI, np.array(RI, dtype=np.int64))
    assert np.array_equal(model._RF, np.array(RF, dtype=float))


def test_identify_paper_on_two_processes_equals_main():
    from hnfn_auv.ident.experiments import identify_paper

    res = identify_paper(quick=True, input_sets=("paper", "extended"), workers=2)
    assert res.timing_s["train_workers"] == 2
    got = json.loads(json.dumps(quick_paper_numbers(res)))
    ref = json.loads(REF.read_text())["quick"]
    assert got.keys() == ref.keys()

    def close(a, b):
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
        return a == b or abs(a - b) <= 1e-9 * abs(b)

    assert close(got, ref)
    with pytest.raises(ValueError, match="workers"):
        identify_paper(quick=True, input_sets=("paper",), workers=0)
