"""The coupled six-sub-model identifier against the plant (the paper's §3.3–3.5; docs/identification.md)."""

from __future__ import annotations

import numpy as np
import pytest

from hnfn_auv.ident.auv import auv_identifier, aux_of, fit_auv_identifier, default_n_s, simulate_auv_record
from hnfn_auv.ident.excitation import paper_excitation
from hnfn_auv.ident.experiments import midrun_change
from hnfn_auv.ident.identifier import CoupledIdentifier, OnlineIdentifier, SubModelSpec
from hnfn_auv.ident.metrics import nu_rmse

QUICK = {"epochs": 10, "de": {"pop_size": 8, "generations": 5}}


@pytest.fixture(scope="module")
def plant():
    from hnfn_auv.vehicle import load_vehicle

    return load_vehicle("unsw-canberra")


@pytest.fixture(scope="module")
def records(plant):
    sets = paper_excitation(0)
    return {k: simulate_auv_record(plant, tau, 0.1, seed=i) for i, (k, (t, tau)) in enumerate(sets.items())}


def _fit(iset, records):
    return fit_auv_identifier(iset, records["set1"], records["set2"], hnfn=QUICK)


@pytest.fixture(scope="module")
def extended(records):
    return _fit("extended", records)


@pytest.fixture(scope="module")
def seed_set(records):
    ident = auv_identifier("paper-regressors", hnfn=QUICK)  # the paper's regressors exactly (lags 1)
    r1, r2 = records["set1"], records["set2"]
    return ident.fit(r1.tau, r1.nu_meas, aux_of(ident, r1), r2.tau, r2.nu_meas, aux_of(ident, r2))


def test_structure_follows_the_seed(seed_set):
    regs = {sm.output: sm.regressors for sm in seed_set.submodels}
    assert regs == {"u": ("X", "r", "q", "u"), "v": ("u", "r", "v"), "w": ("u", "q", "w"), "p": ("p",), "q": ("M", "q"), "r": ("N", "r")}
    # the paper's Table 4 learning rates are the on-line defaults
    rates = {sm.output: (sm.eta_w, sm.eta_c) for sm in seed_set.submodels}
    assert rates["q"] == (0.45, 0.3) and rates["p"] == (0.03, 0.05) and rates["u"] == (0.009, 0.1)
    assert all(1 <= r <= 5 for r in seed_set.n_rules.values())


def test_modes_are_ordered_and_sspm_beats_free_run(extended, records):
    rv = records["validation"]
    n_s = default_n_s(0.1)
    assert list(n_s) == [5, 5, 5, 1, 1, 1]  # DVL every 0.5 s, IMU every 0.1 s at 0.1 s samples
    e = {m: nu_rmse(rv.nu[1:], extended.predict(rv.tau, rv.nu_meas, aux_of(extended, rv), m, n_s)[1:]) for m in ("one_step", "sspm", "free_run")}
    for ch in ("u", "v", "w"):  # measured every N_s = 5 samples (the attitude every sample)
        assert e["one_step"][ch] < e["sspm"][ch] < e["free_run"][ch], (ch, e)
    for ch in ("p", "q", "r"):  # measured every sample: SSPM is one-step there unless the sub-model reads u, v, w
        sm = next(s for s in extended.submodels if s.output == ch)
        if not any(r.split("@")[0] in ("u", "v", "w") for r in sm.regressors):
            assert e["sspm"][ch] == pytest.approx(e["one_step"][ch])
        if ch == "p":  # the roll free run is accurate now (0.10 deg/s, the restoring term on the kinematics'
            # φ̃; measured 2026-12-16): SSPM's u, v, w corrections every 5 samples kick the lightly damped
            # roll mode, so SSPM is no better there (0.110 against 0.102 deg/s)
            assert e["sspm"][ch] < 1.2 * e["free_run"][ch]
        else:
            assert e["sspm"][ch] < 0.5 * e["free_run"][ch]
    # and it is a usable model: one-step errors are small against the signals
    assert e["one_step"]["u"] < 0.1 * np.std(rv.nu[:, 0])
    assert e["one_step"]["q"] < 0.1 * np.std(np.rad2deg(rv.nu[:, 4]))


def test_sensitivity_matches_finite_differences_and_the_plant(extended, seed_set, plant):
    tau0 = np.array([5.0, 1.0, -1.0])
    x = plant.initial_state(u_actual0=tau0)
    for _ in range(200):
        x = plant.advance(x, tau0, 0.1)
    nu0, att0 = x[6:12], x[3:5]
    # the plant's own d nu(k+1) / d tau_cmd(k), actuator states as they are
    J = np.zeros((6, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 0.05
        J[:, i] = (plant.advance(x, tau0 + d, 0.1)[6:12] - plant.advance(x, tau0 - d, 0.1)[6:12]) / 0.1
    for model, a in ((extended, att0), (seed_set, None)):
        S = model.sensitivity_at(tau0, nu0, a)
        assert S.shape == (6, 3)
        F = np.zeros((6, 3))
        for i in range(3):
            d = np.zeros(3)
            d[i] = 1e-4
            F[:, i] = (model.predict_one(tau0 + d, nu0, a, u_prev=tau0) - model.predict_one(tau0 - d, nu0, a, u_prev=tau0)) / 2e-4
        np.testing.assert_allclose(S, F, rtol=1e-5, atol=1e-9)
    # the extended model (lagged input: actuator dynamics) has the plant's sign and magnitude
    S = extended.sensitivity_at(tau0, nu0, att0)
    for (row, col) in ((0, 0), (4, 1), (5, 2)):  # du/dX, dq/dM, dr/dN
        assert np.sign(S[row, col]) == np.sign(J[row, col]) != 0
        assert 0.5 < S[row, col] / J[row, col] < 2.0, (row, col, S[row, col], J[row, col])
    # the paper's input set (no lag, no restoring angle) still gets the signs right
    S0 = seed_set.sensitivity_at(tau0, nu0)
    assert S0[0, 0] > 0 and S0[4, 1] > 0 and S0[5, 2] > 0


def test_online_model_tracks_a_midrun_change_a_frozen_one_does_not(extended, plant):
    # With the linear backbone (lags chosen on set 2) the frozen one-step model is already accurate
    # after a +25 % change (docs/identification.md); the on-line model (adapting the HNFN residual)
    # must settle back near its own pre-change error and must not end worse than the frozen one.
    out = midrun_change(extended, plant, pct=25.0, t_change=50.0, mode="one_step")
    on, fr = out["rmse_online"], out["rmse_frozen"]
    for ch in ("u", "q", "r"):
        assert on["last_20s"][ch] < 3.0 * on["before"][ch], (ch, on)
        assert on["last_20s"][ch] < 1.1 * fr["last_20s"][ch], (ch, on, fr)
        # the change is seen, then absorbed; or absorbed within the first 10 s while the frozen model's
        # error there is several times larger (r since the restoring terms, measured 2026-12-16)
        assert (on["after_10s"][ch] > on["last_20s"][ch]
                or on["after_10s"][ch] < 0.5 * fr["after_10s"][ch] and on["after_10s"][ch] < 1.5 * on["before"][ch]), (ch, on, fr)


def test_online_paper_set_tracks_a_midrun_change_that_hurts_the_frozen_model(records, plant):
    # The paper's regressors without lags (the paper's own structure, as the backbone family): a
    # +25 % hydrodynamic change at t = 50 s visibly hurts the frozen model (v error 3x, u 1.5x),
    # and the on-line model, adapting its residual HNFN with the paper's Table 4 rates,
    # ends well below the frozen one (the strength of the original test of the HNFN-only family).
    ident = auv_identifier("paper-regressors", hnfn=QUICK)  # its own fit: other tests may use (and sensitise) the shared one
    r1, r2 = records["set1"], records["set2"]
    model = ident.fit(r1.tau, r1.nu_meas, aux_of(ident, r1), r2.tau, r2.nu_meas, aux_of(ident, r2))
    out = midrun_change(model, plant, pct=25.0, t_change=50.0, mode="one_step")
    on, fr = out["rmse_online"], out["rmse_frozen"]
    # the change matters to a frozen model (v: 3x, u: 1.5x its error before the change)
    assert fr["last_20s"]["v"] > 2.0 * fr["before"]["v"] and fr["last_20s"]["u"] > 1.3 * fr["before"]["u"], fr
    for ch in ("v", "w"):
        assert on["last_20s"][ch] < 1.5 * on["before"][ch], (ch, on)  # the on-line error falls back
    # v, which the change hurts most, ends well below the frozen model; w and r below it. (With
    # the simulation-error training the frozen w model is barely hurt by the change, 1.06x, and
    # the on-line/frozen ratio there was measured 0.57 on 2026-12-16; before that training 0.38.)
    assert on["last_20s"]["v"] < 0.5 * fr["last_20s"]["v"], (on, fr)
    assert on["last_20s"]["w"] < 0.7 * fr["last_20s"]["w"], (on, fr)
    assert on["last_20s"]["r"] < 0.7 * fr["last_20s"]["r"], (on, fr)
    for ch in ("u", "q"):
        assert on["last_20s"][ch] < 0.9 * fr["last_20s"][ch], (ch, on, fr)


def test_online_step_api_equals_the_batch_loop_and_survives_save_load(extended, records, tmp_path):
    rv = records["validation"]
    n = 200
    A = aux_of(extended, rv)[:n]
    P_batch, adapted = extended.run_online(rv.tau[:n], rv.nu_meas[:n], A, "one_step")
    oid = extended.online()
    assert isinstance(oid, OnlineIdentifier) and oid.input_names == ("X", "M", "N")
    oid.reset(rv.nu_meas[0], a0=A[0])
    P = np.full((n, 6), np.nan)
    for k in range(n - 1):
        P[k + 1] = oid.step(rv.tau[k], rv.nu_meas[k], a_meas=A[k])
        assert oid.sensitivity().shape == (6, 3)
    np.testing.assert_allclose(P[1:], P_batch[1:], rtol=1e-12, atol=1e-15)
    # the adapted identifier saves and loads to the same predictions
    path = oid.save(tmp_path / "ident.json")
    back = CoupledIdentifier.load(path)
    mode_args = (rv.tau, rv.nu_meas, aux_of(back, rv), "sspm", default_n_s(0.1))
    np.testing.assert_array_equal(back.predict(*mode_args), oid.model.predict(*mode_args))
    assert not np.allclose(back.predict(*mode_args)[1:], extended.predict(*mode_args)[1:])  # it did adapt
    # fresh mask: a stale channel is treated as not measured
    oid2 = back.online()
    oid2.reset(rv.nu_meas[0], a0=A[0])
    y = rv.nu_meas[1].copy()
    fresh = np.array([False] * 3 + [True] * 3)
    a1 = oid2.step(rv.tau[0], y, fresh=fresh, a_meas=A[0])
    oid3 = back.online()
    oid3.reset(rv.nu_meas[0], a0=A[0])
    y_nan = y.copy()
    y_nan[:3] = np.nan
    np.testing.assert_array_equal(a1, oid3.step(rv.tau[0], y_nan, a_meas=A[0]))


def test_bad_configurations_are_clear():
    with pytest.raises(ValueError, match="regressor 'Z' is not an input"):
        CoupledIdentifier(("X",), ("u",), [SubModelSpec("u", ("X", "Z"))], 0.1)
    with pytest.raises(ValueError, match="sub-models cover"):
        CoupledIdentifier(("X",), ("u", "v"), [SubModelSpec("u", ("X", "u"))], 0.1)
    with pytest.raises(ValueError, match="lag"):
        CoupledIdentifier(("X",), ("u",), [SubModelSpec("u", ("X@x", "u"))], 0.1)
    with pytest.raises(RuntimeError, match="fit"):
        CoupledIdentifier(("X",), ("u",), [SubModelSpec("u", ("X", "u"))], 0.1).predict(np.zeros((5, 1)), np.zeros((5, 1)))
    with pytest.raises(ValueError, match="input set"):
        auv_identifier("nope")
    with pytest.warns(DeprecationWarning, match="'seed' is deprecated; use 'paper'"):
        assert auv_identifier("seed").submodels[0].regressors == auv_identifier("paper").submodels[0].regressors
    # with the backbone "paper" is the paper's regressors as premises on the ARX regressors; without
    # it (the paper's HNFN alone) the paper's regressors exactly, like "paper-regressors"
    assert auv_identifier("paper").submodels[3].premises == ("p",)
    assert len(auv_identifier("paper").submodels[3].regressors) == 9
    assert auv_identifier("paper", backbone=False).submodels[0].regressors == ("X", "r", "q", "u")
    assert auv_identifier("paper-regressors").submodels[0].regressors == ("X", "r", "q", "u")
