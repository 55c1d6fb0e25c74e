"""Stage 2 of the controller generation (DE on the identified model) and the extended identifier."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hnfn_auv.control.adaptation import AdaptationConfig, LoopParams
from hnfn_auv.control.base import Measurement, Reference
from hnfn_auv.control.generation import (
    DEBudget,
    GenerationConfig,
    _scaled,
    hnfn_factory,
    model_tracking_cost,
    stage2,
    stage2_bounds,
    stage2_dimension,
    training_references,
)
from hnfn_auv.control.hnfn_controller import HNFNAutopilot


def pd_loop(name, k1, k2, ge, gde, scale, lo, hi, rules=3):
    c = np.column_stack([np.linspace(-0.7, 0.7, rules), np.zeros(rules)])
    s = np.full((rules, 2), 0.7)
    W = np.zeros((8, rules))
    W[1] = k1
    W[4] = k2
    return LoopParams(name, c, s, W, ge, gde, scale, lo, hi)


def loops():
    return [
        pd_loop("surge", 0.6, 0.2, 1 / 5.0, 1 / 0.2, 10.0, -10.0, 10.0, rules=4),
        pd_loop("pitch", 0.3, 0.1, 1 / 0.2, 1 / 0.02, 5.0, -5.0, 5.0),
        pd_loop("yaw", 0.3, 0.1, 1 / 0.5, 1 / 0.05, 5.0, -5.0, 5.0),
    ]


class LinearModel:
    """Stand-in for an on-line identifier in free run: ν(k+1) = a ν(k) + B τ(k) (u, v, w, p, q, r)."""

    output_names = ("u", "v", "w", "p", "q", "r")
    input_names = ("X", "M", "N")

    def __init__(self):
        self.B = np.zeros((6, 3))
        self.B[0, 0], self.B[4, 1], self.B[5, 2] = 0.01, 0.004, 0.004
        self.a = np.array([0.99, 0.9, 0.9, 0.9, 0.95, 0.95])

    def reset(self, nu0, a0=None):
        self.nu = np.array(nu0, float)

    def step(self, tau, nu_meas, fresh=None, a_meas=None, adapt=True):
        self.nu = self.a * self.nu + self.B @ np.asarray(tau, float)
        return self.nu.copy()

    def sensitivity(self):
        return self.B.copy()


def test_network_search_parameters_and_bounds():
    L = loops()
    assert stage2_dimension(L, "gains") == 9
    assert stage2_dimension(L, "network") == 9 + 3 * (4 + 3 + 3)
    with pytest.raises(ValueError, match="stage 2 search"):
        stage2_dimension(L, "everything")
    de = DEBudget()
    lo, hi = stage2_bounds(L, "network", de)
    assert np.allclose(hi[:9], math.log(4.0)) and np.allclose(lo, -hi)
    assert np.allclose(hi[9:12], [math.log(2.0), 0.5, math.log(2.0)])
    # z = 0 is the stage-1 controller, in both searches
    for search in ("gains", "network"):
        for a, b in zip(L, _scaled(L, np.zeros(stage2_dimension(L, search)), search)):
            assert np.array_equal(a.weights, b.weights) and np.array_equal(a.centres, b.centres)
            assert np.array_equal(a.sigmas, b.sigmas) and a.error_gain == b.error_gain
    # one rule's parameters act on that rule only, and stay inside the adaptation's bounds
    z = np.zeros(stage2_dimension(L, "network"))
    o = 9 + 3 * 4  # first rule of the pitch loop
    z[o:o + 3] = (math.log(2.0), 0.5, -math.log(2.0))
    S = _scaled(L, z, "network")
    assert np.allclose(S[1].weights[:, 0], 2.0 * L[1].weights[:, 0])
    assert np.allclose(S[1].weights[:, 1:], L[1].weights[:, 1:])
    assert S[1].centres[0, 0] == pytest.approx(L[1].centres[0, 0] + 0.5) and S[1].centres[0, 1] == L[1].centres[0, 1]
    assert np.allclose(S[1].sigmas[0], 0.5 * L[1].sigmas[0]) and np.allclose(S[1].sigmas[1:], L[1].sigmas[1:])
    assert S[0].meta["stage2_search"] == "network"
    z[o + 1] = 5.0  # far outside the box: the centre is still bounded
    assert abs(_scaled(L, z, "network")[1].centres[0, 0]) <= 1.5


@pytest.mark.parametrize("search", ["gains", "network"])
def test_stage2_uses_the_budget_and_never_ends_worse_than_stage1(search):
    L = loops()
    refs = training_references(0.1, 20.0, 1, seed=3)
    cfg = GenerationConfig(de=DEBudget(pop_size=5, generations=2))
    evaluations = []

    def factory():
        evaluations.append(1)
        return LinearModel()

    new, info = stage2(L, factory, refs, cfg, search=search)
    assert len(evaluations) == cfg.de.evaluations == info["evaluations"] == 15
    assert info["search"] == search and info["dimension"] == stage2_dimension(L, search) == len(info["z"])
    limits = np.array([[lp.output_min, lp.output_max] for lp in L])
    j1 = model_tracking_cost(LinearModel, hnfn_factory(L), refs, limits, cfg.cost_weights, cfg.effort_weight)
    j2 = model_tracking_cost(LinearModel, hnfn_factory(new), refs, limits, cfg.cost_weights, cfg.effort_weight)
    assert info["cost_stage1"] == pytest.approx(j1, rel=1e-12)  # the first evaluation is the stage-1 controller
    assert info["cost_stage2"] == pytest.approx(j2, rel=1e-12)  # the reported cost is the returned controller's
    assert j2 <= j1
    lo, hi = stage2_bounds(L, search, cfg.de)
    assert np.all(np.asarray(info["z"]) >= lo) and np.all(np.asarray(info["z"]) <= hi)


class SpyExtended(LinearModel):
    """Declares a measured attitude (like the extended input set) and records what it is fed."""

    def __init__(self):
        super().__init__()
        self.model = type("M", (), {"aux": {"phi": "p", "theta": "q"}})()
        self.resets, self.fed = [], []

    @property
    def aux_names(self):
        return ("phi", "theta")

    def reset(self, nu0, a0=None):
        self.resets.append(None if a0 is None else np.array(a0))
        super().reset(nu0)

    def step(self, tau, nu_meas, fresh=None, a_meas=None, adapt=True):
        self.fed.append(None if a_meas is None else np.array(a_meas))
        return super().step(tau, nu_meas)


def test_autopilot_feeds_measured_attitude_to_an_identifier_that_uses_it():
    spy = SpyExtended()
    ap = HNFNAutopilot(loops(), AdaptationConfig(enabled=True), spy)
    for k, (phi, th) in enumerate(((0.01, 0.1), (0.02, 0.12), (0.03, 0.14))):
        y = np.zeros(12)
        y[3], y[4], y[6] = phi, th, 0.8
        fresh = np.ones(12, bool)
        if k == 2:
            fresh[4] = False  # theta not fresh at this sample: the identifier gets NaN for it
        ap.step(Measurement(0.1 * k, y, fresh), Reference(0.1 * k, 0.0, 0.0, 1.0, 0.8), 0.1)
    assert len(spy.resets) == 1 and np.allclose(spy.resets[0], [0.01, 0.1])
    assert np.allclose(spy.fed[0], [0.01, 0.1]) and np.allclose(spy.fed[1], [0.02, 0.12])
    assert spy.fed[2][0] == 0.03 and np.isnan(spy.fed[2][1])
    assert np.all(np.isfinite(ap.last_jp))


def test_autopilot_with_a_fitted_extended_identifier_uses_the_measured_pitch():
    from hnfn_auv.ident.auv import auv_identifier, aux_of, simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    ex = paper_excitation(0)
    r1, r2 = (simulate_auv_record(veh, ex[k][1][:300], 0.1, seed=i) for i, k in enumerate(list(ex)[:2]))
    m = auv_identifier("extended", 0.1, hnfn={"epochs": 3, "de": {"pop_size": 4, "generations": 1}}, candidates=False,
                       attitude=True)
    m.fit(r1.tau, r1.nu_meas, aux_of(m, r1), r2.tau, r2.nu_meas, aux_of(m, r2))
    # the restoring terms get their least-squares coefficients (fit_auv_identifier's product family
    # chooses them per sub-model; here by hand, the test is about the autopilot feeding the pitch)
    for j in range(len(m.submodels)):
        X, y = m.regression_data(j, r1.tau, r1.nu_meas, aux_of(m, r1))
        th = np.linalg.lstsq(np.column_stack([X, np.ones(len(y))]), y, rcond=None)[0]
        m.lin_[j] = np.concatenate([[th[-1]], th[:-1]])
    m._pack()
    preds = {}
    for theta in (0.0, 0.3):
        ap = HNFNAutopilot(loops(), AdaptationConfig(enabled=True), m.online())
        assert ap.identifier.aux_names == ("phi", "theta")
        for k in range(10):
            y = np.zeros(12)
            y[4], y[6] = theta, 0.8
            ap.step(Measurement(0.1 * k, y, np.ones(12, bool)), Reference(0.1 * k, 0.0, theta, 1.0, 0.8), 0.1)
            if k == 0:  # first sample: nothing learnt yet (later the constant fake measurements are learnt)
                preds[theta] = ap.identifier.prediction
        assert ap.identifier.steps == 10 and np.all(np.isfinite(ap.last_jp)) and ap.ident_failures == 0
    # the pitch sub-model has sin(theta) as a regressor (restoring moment): the measured pitch lowers its q prediction
    assert preds[0.3][4] < preds[0.0][4] - 1e-4
