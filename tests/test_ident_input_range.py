"""Validation inputs outside the estimation range are counted and flagged (``metrics.input_range_excursions``,
``identify_log``'s diagnostics and warnings)."""

from __future__ import annotations

import numpy as np
import pytest

from hnfn_auv.ident.from_logs import identify_log
from hnfn_auv.ident.logs import LogData
from hnfn_auv.ident.metrics import first_input_excursion, input_range_excursions


def test_counts_and_first_time_of_inputs_beyond_the_estimation_range():
    U_est = np.column_stack([np.linspace(-1, 1, 50), np.linspace(0, 6.3, 50)])
    U_val = np.column_stack([np.linspace(-0.9, 0.9, 20), np.r_[np.full(12, 3.0), np.full(8, 8.8)]])
    U_val[3, 0] = np.nan  # a missing sample is not an excursion
    t = 100.0 + 8.0 * np.arange(20)
    ex, msgs = input_range_excursions(t, U_val, U_est, ("batt", "mot"))
    assert ex["batt"]["count"] == 0 and ex["batt"]["first_time"] is None
    assert ex["mot"]["count"] == 8 and ex["mot"]["first_time"] == 100.0 + 8.0 * 12
    assert ex["mot"]["training_range"] == pytest.approx([-0.063, 6.363])  # widened by 1 % of the span
    assert len(msgs) == 1 and "'mot'" in msgs[0] and "8 of 20" in msgs[0] and "t = 196" in msgs[0]
    ex, msgs = input_range_excursions(t, U_est[:20], U_est, ("batt", "mot"))
    assert msgs == [] and all(v["count"] == 0 for v in ex.values())
    # a hair past the edge (0.5 % of the span) is not flagged, 1.5 % is
    U_val[:, 1] = 3.0
    U_val[5, 1] = 6.3 + 0.005 * 6.3
    assert input_range_excursions(t, U_val, U_est, ("batt", "mot"))[0]["mot"]["count"] == 0
    U_val[5, 1] = 6.3 + 0.015 * 6.3
    assert input_range_excursions(t, U_val, U_est, ("batt", "mot"))[0]["mot"]["count"] == 1


def test_first_input_excursion_is_the_first_row_outside_the_widened_range():
    U_est = np.column_stack([np.linspace(-1, 1, 50), np.linspace(0, 6.3, 50)])
    U_val = np.column_stack([np.zeros(20), np.full(20, 3.0)])
    assert first_input_excursion(U_val, U_est) == 20  # none leaves: the whole record
    U_val[3, 0] = np.nan  # missing, not an excursion
    U_val[7, 1] = 6.3 + 0.005 * 6.3  # within the 1 % margin
    U_val[11, 0] = -1.0 - 0.015 * 2.0  # beyond it, below
    U_val[15, 1] = 9.0
    assert first_input_excursion(U_val, U_est) == 11
    assert first_input_excursion(U_val, U_est, margin=0.0) == 7


def _log(u, source):
    y = np.zeros(u.size)
    for k in range(u.size - 1):
        y[k + 1] = 0.7 * y[k] + 0.3 * u[k]
    return LogData(source=source, t=np.arange(u.size) * 0.5, dt=0.5, input_names=("d",), output_names=("y",),
                   U=u[:, None].copy(), Y=y[:, None].copy())


def test_identify_log_reports_validation_inputs_beyond_the_estimation_range(monkeypatch):
    from hnfn_auv.ident import crossval, from_logs

    # the selection does not matter here: without its simulation-error training (fast)
    monkeypatch.setattr(from_logs, "select_cv", lambda *a, **k: crossval.select_cv(*a, **{**k, "train": False}))
    rng = np.random.default_rng(4)
    u_est = np.repeat(rng.uniform(-1, 1, 24), 10)
    u_est[:10], u_est[10:20] = -1.0, 1.0  # the estimation range is [-1, 1]
    est = _log(u_est, "est.csv")
    u_val = np.repeat(rng.uniform(-0.9, 0.9, 15), 10)
    u_val[100:110] = 1.5  # beyond the estimation record's inputs
    res = identify_log(est, validation=_log(u_val, "val.csv"))
    d = res.metrics["diagnostics"]
    assert d["inputs_outside_estimation_range"]["val.csv"]["d"]["count"] == 10
    assert d["inputs_outside_estimation_range"]["val.csv"]["d"]["first_time"] == 50.0
    assert any("'d' leaves its estimation range" in w and "(val.csv)" in w for w in d["warnings"])
    # the free run scored before the first excursion (sample 100, t = 50), by hand from the predictions
    w = res.metrics["free_run_within_estimation_range"]
    k0 = max(res.model.max_lag + 1, res.arx.na, res.arx.nb)
    assert w["samples"] == 100 - k0 and w["of"] == 150 - k0 and w["first_excursion_time"] == [50.0]
    y = res.sets["validation"][0].Y[k0:100, 0]
    for key, m in (("hnfn", "hnfn_free_run"), ("arx", "arx_free_run")):
        assert w[key]["y"] == pytest.approx(np.sqrt(np.mean((res.predictions[m][0][k0:100, 0] - y) ** 2)), rel=1e-12)
    assert w["ratio_hnfn_to_arx"]["y"] == pytest.approx(w["hnfn"]["y"] / w["arx"]["y"])
    assert w["hnfn"]["y"] != pytest.approx(res.metrics["hnfn"]["free_run"]["y"])  # not the whole record's score
