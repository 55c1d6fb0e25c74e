"""The backbone family (linear ARX backbone + HNFN residual): linear special case, selection
without validation data, residual analysis, multi-experiment boundaries, diagnostics, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hnfn_auv.cli import app
from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.from_logs import identify_log
from hnfn_auv.ident.logs import LogData, LogError
from hnfn_auv.ident.metrics import excitation_warnings, residual_correlations, stuck_predictions

DATA = Path(__file__).parent / "data"
runner = CliRunner()


def _aprbs(rng, n, levels=(-1.0, 1.0), hold=(3, 15)):
    out = np.empty(n)
    k = 0
    while k < n:
        h = int(rng.integers(*hold))
        out[k:k + h] = rng.uniform(*levels)
        k += h
    return out


def _linear_log(n=3000, seed=0, noise=0.002, source="linear.csv"):
    """A 2-input, 2-output linear ARX(2, 2) system with white equation noise."""
    rng = np.random.default_rng(seed)
    U = np.column_stack([_aprbs(rng, n), _aprbs(rng, n)])
    Y = np.zeros((n, 2))
    for k in range(1, n - 1):
        Y[k + 1, 0] = 1.2 * Y[k, 0] - 0.5 * Y[k - 1, 0] + 0.1 * Y[k, 1] + 0.3 * U[k, 0] + 0.1 * U[k - 1, 1]
        Y[k + 1, 1] = 0.7 * Y[k, 1] - 0.05 * Y[k, 0] + 0.2 * U[k, 1] - 0.1 * U[k - 1, 0]
        Y[k + 1] += noise * rng.standard_normal(2)
    t = np.arange(n) * 0.1
    return LogData(source=source, t=t, dt=0.1, input_names=("a", "b"), output_names=("y1", "y2"), U=U, Y=Y)


@pytest.fixture(scope="module")
def linear_result():
    return identify_log(_linear_log())


def test_linear_system_is_recovered_and_matches_arx_free_run(linear_result):
    m = linear_result.metrics
    for n in ("y1", "y2"):
        h, a = m["hnfn"]["free_run"][n], m["arx"]["free_run"][n]
        assert h <= 1.02 * a, (n, h, a)
    # it recovers the system: on a fresh noise-free record its free run reproduces the true
    # outputs within 0.5 % of their standard deviation (as ARX does). At lag 2 the backbone's
    # coefficients are the true ones; at a higher lag an output-error trained backbone spreads
    # the same dynamics over the extra lags, so the comparison is made on the responses.
    model = linear_result.model
    fresh = _linear_log(2000, seed=7, noise=0.0)
    k0 = 5
    P = model.predict(fresh.U, fresh.Y, None, "free_run")[k0:]
    Q = linear_result.arx.simulate(fresh.Y, fresh.U, "free_run")[k0:]
    sd = np.std(fresh.Y[k0:], axis=0)
    assert np.all(np.sqrt(np.mean((P - fresh.Y[k0:]) ** 2, axis=0)) / sd < 0.005)
    assert np.all(np.sqrt(np.mean((Q - fresh.Y[k0:]) ** 2, axis=0)) / sd < 0.005)
    assert m["hnfn_structure"]["lags"] >= 2
    # the ARX baseline's orders come from the same blocked cross-validation: the true (2, 2)
    assert m["arx_orders"] == {"na": 2, "nb": 2}
    assert m["hnfn_structure"]["arx_reference"]["rule"].startswith("blocked cross-validation")
    if m["hnfn_structure"]["lags"] == 2:  # y1(k+1) = 1.2 y1 - 0.5 y1(k-1) + 0.1 y2 + 0.3 a + 0.1 b(k-1)
        coef = dict(zip(model.submodels[0].regressors, model.lin_[0][1:]))
        assert coef["y1"] + 1.0 == pytest.approx(1.2, abs=0.02)  # increment model: ỹ(k) enters with +1
        assert coef["y1@1"] == pytest.approx(-0.5, abs=0.02)
        assert coef["a"] == pytest.approx(0.3, abs=0.01) and coef["b@1"] == pytest.approx(0.1, abs=0.01)


def _fitted_state(res):
    d = res.model.to_dict()
    return json.dumps(d, sort_keys=True), res.arx.to_dict()


def test_selection_uses_no_validation_data():
    est = _linear_log(2000, seed=1)
    val = _linear_log(600, seed=2, source="val.csv")
    poisoned = LogData(**{**val.__dict__, "Y": val.Y * 50.0 + 3.0, "U": val.U[::-1].copy()})
    a = identify_log(est, validation=val)
    b = identify_log(est, validation=poisoned)
    assert _fitted_state(a) == _fitted_state(b)
    assert a.metrics["hnfn_structure"]["tried"] == b.metrics["hnfn_structure"]["tried"]
    assert a.metrics["hnfn"]["free_run"] != b.metrics["hnfn"]["free_run"]  # only the scores change


def test_residual_correlations_against_a_hand_computation():
    rng = np.random.default_rng(3)
    e = rng.standard_normal(60)
    e[7] = np.nan
    U = rng.standard_normal((60, 2))
    r = residual_correlations(e, U, ("p", "q"), max_lag=4)
    ok = np.isfinite(e)
    ec = np.where(ok, e - e[ok].mean(), 0.0)
    den = sum(v * v for v in ec)
    for tau in range(5):
        s = sum(ec[t] * ec[t + tau] for t in range(60 - tau))
        assert r["autocorrelation"][tau] == pytest.approx(s / den, rel=1e-12)
    uc = U[:, 1] - U[:, 1].mean()
    du = sum(v * v for v in uc)
    for i, tau in enumerate(range(-4, 5)):
        s = sum(ec[t + tau] * uc[t] for t in range(60) if 0 <= t + tau < 60)
        assert r["cross_correlation"]["q"][i] == pytest.approx(s / np.sqrt(den * du), rel=1e-12)
    assert r["bound"] == pytest.approx(1.96 / np.sqrt(59))
    assert r["autocorrelation"][0] == pytest.approx(1.0)
    assert r["outside"]["autocorrelation"] == sum(abs(v) > r["bound"] for v in r["autocorrelation"][1:])


def test_multi_experiment_records_are_never_joined():
    a, b = _linear_log(800, seed=4), _linear_log(800, seed=5)
    b = LogData(**{**b.__dict__, "Y": b.Y + 5.0})  # a different operating point: a join would be a jump
    # ARX on two records = least squares on the rows built inside each record
    m2 = ARXModel(2, 2).fit([a.Y, b.Y], [a.U, b.U])
    joined = ARXModel(2, 2).fit(np.vstack([a.Y, b.Y]), np.vstack([a.U, b.U]))
    from hnfn_auv.ident.arx import _regressors, lstsq_scaled

    rows = [_regressors(y, u, 2, 2) for y, u in ((a.Y, a.U), (b.Y, b.U))]
    theta = lstsq_scaled(np.vstack([r[0] for r in rows]), np.vstack([r[1] for r in rows]))
    np.testing.assert_allclose(m2.theta_, theta, rtol=1e-10, atol=1e-12)
    assert not np.allclose(m2.theta_, joined.theta_, atol=1e-4)
    # the HNFN identifier: training pairs per record, n_i - lag - 1 from each
    res = identify_log([a, b])
    model = res.model
    recs = model._records([a.U, b.U], [a.Y, b.Y], None)
    X, y = model._pairs(0, recs)
    assert X.shape[0] == sum(r.n - model.max_lag - 1 for r in (a, b))
    # each validation record is simulated from its own initial conditions
    assert [p.source for p in res.sets["validation"]] == ["linear.csv", "linear.csv"]
    P = res.predictions["hnfn_free_run"]
    assert len(P) == 2 and abs(np.nanmean(P[1]) - np.nanmean(res.sets["validation"][1].Y)) < 1.0


def test_stuck_and_clipped_predictions_and_flat_inputs_are_flagged():
    t = np.arange(100) * 0.1
    y = np.sin(t)[:, None]
    p = y.copy()
    p[40:] = 0.5  # sticks at 0.5 from t = 4 s
    info = stuck_predictions(t, y, p, ("y",), np.array([-0.5]), np.array([0.5]))["y"]
    assert info["stuck"] and info["stuck_from"] == pytest.approx(4.0) and info["stuck_samples"] == 60
    assert info["clipped"] >= 60 and info["first_clipped_time"] is not None
    assert not stuck_predictions(t, y, y, ("y",))["y"]["stuck"]
    w = excitation_warnings(np.column_stack([np.sin(t), np.cos(t)]), np.column_stack([np.sin(t), np.full(100, 0.3)]), ("a", "b"))
    assert len(w) == 1 and "'b' barely moves" in w[0]


def test_identify_cli_with_validation_file_writes_diagnostics(tmp_path):
    out = tmp_path / "tanks"
    r = runner.invoke(app, ["identify", "--data", str(DATA / "cascaded_tanks_estimation.csv"), "--validation-data",
                            str(DATA / "cascaded_tanks_validation.csv"), "--time", "k", "--inputs", "u", "--outputs", "y",
                            "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "metrics.json").read_text())
    m = doc["metrics"]
    assert [p["source"] for p in m["split"]["validation"]] == [str(DATA / "cascaded_tanks_validation.csv")]
    assert m["split"]["set1"][0]["n"] == 768 and m["split"]["set2"][0]["n"] == 256
    res = m["diagnostics"]["residuals"]["one_step"]["y"]
    assert len(res["autocorrelation"]) == 26 and set(res["cross_correlation"]) == {"u"} and res["bound"] > 0
    ex = m["diagnostics"]["excursions"]["free_run"]
    assert set(next(iter(ex.values()))["y"]) == {"count", "first_time", "training_range"}
    assert (out / "residuals_one_step.png").stat().st_size > 10_000
    assert all(np.isfinite(v) for who in ("hnfn", "arx") for v in m[who]["free_run"].values())


def test_identify_cli_glob_data_and_clear_errors(tmp_path):
    r = runner.invoke(app, ["identify", "--data", str(DATA / "cascaded_tanks_*.csv"), "--time", "k", "--inputs", "u",
                            "--outputs", "y", "--out", str(tmp_path / "glob")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "glob" / "metrics.json").read_text())
    assert len(doc["metrics"]["split"]["set1"]) == 2  # two experiments, each split on its own
    big = tmp_path / "big.csv"
    rows = np.loadtxt(DATA / "cascaded_tanks_estimation.csv", delimiter=",", skiprows=1)
    np.savetxt(big, np.column_stack([rows[:, 0], rows[:, 1], rows[:, 2] * 1e200]), delimiter=",", header="k,u,y", comments="")
    r = runner.invoke(app, ["identify", "--data", str(big), "--time", "k", "--inputs", "u", "--outputs", "y", "--out",
                            str(tmp_path / "big")])
    assert r.exit_code == 2 and "column 'y' holds values up to" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["identify", "--data", str(tmp_path / "none*.csv"), "--time", "k", "--inputs", "u", "--outputs",
                            "y", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no file matches" in r.output
    r = runner.invoke(app, ["identify-paper", "--seed", "-1", "--out", str(tmp_path / "p")])
    assert r.exit_code == 2 and "--seed: expected an integer >= 0, got -1" in r.output
