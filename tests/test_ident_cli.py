"""`hnfn-auv identify` and `hnfn-auv identify-paper` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from hnfn_auv.cli import app

runner = CliRunner()
DATA = Path(__file__).parent / "data"


def _synthetic_log(path, n=1500, seed=0, irregular=True):
    """A nonlinear first-order system with a saturating input, logged at irregular times."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    u = np.repeat(rng.uniform(-2, 2, n // 20 + 1), 20)[:n]
    y = np.zeros(n)
    for k in range(n - 1):
        y[k + 1] = 0.9 * y[k] + 0.3 * np.tanh(1.5 * u[k]) - 0.05 * y[k] * abs(y[k])
    t = np.arange(n) * dt + (rng.uniform(-0.02, 0.02, n) if irregular else 0.0)
    t[0] = 0.0
    pd.DataFrame({"time": t, "cmd": u, "speed": y + 0.002 * rng.standard_normal(n), "other": 1.0}).to_csv(path, index=False)
    return path


def test_identify_end_to_end_and_output_folder_protection(tmp_path):
    data = _synthetic_log(tmp_path / "log.csv")
    out = tmp_path / "out"
    args = ["identify", "--data", str(data), "--inputs", "cmd", "--outputs", "v=speed", "--time", "time", "--dt", "0.1",
            "--units", "v=m/s", "--out", str(out)]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    for f in ("model.json", "arx.json", "metrics.json", "predictions.parquet", "validation_free_run.png", "validation_sspm.png"):
        assert (out / f).is_file(), f
    m = json.loads((out / "metrics.json").read_text())
    met = m["metrics"]
    assert m["data"]["outputs"] == ["v"] and m["units"] == {"v": "m/s"}
    std = met["validation_std"]["v"]
    # a good model of a nonlinear system: free-run error a small fraction of the signal, and the
    # nonlinear HNFN at least as good as the linear ARX on it
    assert met["hnfn"]["free_run"]["v"] < 0.2 * std
    assert met["hnfn"]["one_step"]["v"] <= met["hnfn"]["free_run"]["v"]
    assert met["hnfn"]["free_run"]["v"] < met["arx"]["free_run"]["v"]
    pred = pd.read_parquet(out / "predictions.parquet")
    assert {"t", "measured_v", "hnfn_free_run_v", "arx_free_run_v", "input_cmd"} <= set(pred.columns)
    # the model file loads back
    from hnfn_auv.ident.identifier import CoupledIdentifier

    assert CoupledIdentifier.load(out / "model.json").output_names == ("v",)
    # an existing output folder is never overwritten without --force
    before = (out / "metrics.json").read_bytes()
    r = runner.invoke(app, args)
    assert r.exit_code != 0 and "--force" in r.output
    assert (out / "metrics.json").read_bytes() == before
    r = runner.invoke(app, args + ["--force"])
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--outputs", "nope"], "not found; the file has: 'time', 'cmd', 'speed', 'other'"),
        (["--outputs", "cmd"], "both as input and as output"),
        (["--outputs", "speed", "--limits", "speed=a:b"], "--limits"),
        (["--outputs", "speed", "--split", "0.5,x"], "--split"),
    ],
)
def test_identify_bad_input_is_a_clear_error(tmp_path, extra, message):
    data = _synthetic_log(tmp_path / "log.csv", n=200)
    r = runner.invoke(app, ["identify", "--data", str(data), "--inputs", "cmd", "--time", "time", "--out", str(tmp_path / "o")] + extra)
    assert r.exit_code == 2
    assert message in r.output.replace("\n", "")
    assert "Traceback" not in r.output


def test_identify_unparsable_file(tmp_path):
    p = tmp_path / "x.parquet"
    p.write_text("hello")
    r = runner.invoke(app, ["identify", "--data", str(p), "--inputs", "a", "--outputs", "b", "--dt", "1", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "cannot read as Parquet" in r.output


def test_kvlcc2_zigzag_identifies_end_to_end():
    from hnfn_auv.ident.from_logs import identify_log
    from hnfn_auv.ident.logs import load_log

    names = "time,x0,y0,psi,u,v,r,p,delta,rev,thrust,torque".split(",")
    log = load_log(DATA / "kvlcc2_hsva_z20_10_every10th.dat", "delta", "u,v,r",
                   time="time", sep="whitespace", skip_rows=4, names=names, dt=0.5)
    res = identify_log(log)
    for who in ("hnfn", "arx"):
        for mode in ("one_step", "sspm", "free_run"):
            assert all(np.isfinite(v) for v in res.metrics[who][mode].values())
    # yaw rate in free run: both models follow the zig-zag (error well below the signal's spread)
    assert res.metrics["hnfn"]["free_run"]["r"] < 0.5 * res.metrics["validation_std"]["r"]


def test_identify_paper_quick_layout(tmp_path):
    from hnfn_auv.report.results import IDENT_CONDITIONS, IDENT_MODES, STATES

    out = tmp_path / "paper"
    r = runner.invoke(app, ["identify-paper", "--out", str(out), "--quick"])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "results.json").read_text())
    ident = doc["identification"]
    assert set(ident) == set(IDENT_CONDITIONS)
    for cond in IDENT_CONDITIONS:
        assert set(ident[cond]) == set(IDENT_MODES)
        for mode in IDENT_MODES:
            assert set(ident[cond][mode]) == set(STATES)
    # SSPM (velocities every 5 samples) beats free run; on the +25 % plant the on-line model beats
    # the frozen one with the paper's regressors alone and stays within 10 % of it with the
    # backbones over every signal (the paper's set as premises, and the extended set: ARX-like),
    # whose frozen backbone already predicts the changed plant well (docs/identification.md)
    for iset, factor in (("paper-regressors", 1.0), ("paper", 1.1), ("extended", 1.1)):
        t = doc["identification_by_input_set"][iset]
        assert t["offline"]["sspm"]["u"] < t["offline"]["free_run"]["u"]
        q_on = t["hydro_plus_25pct"]["one_step"]["q"]
        assert q_on < factor * doc["identification_frozen"][iset]["hydro_plus_25pct"]["one_step"]["q"]
    diag = doc["free_run_diagnostics"]  # excursions and stuck/clipped flags of the off-line free run
    for iset in ("paper", "paper-regressors", "extended"):
        assert set(diag[iset]["excursions"]) == set(STATES) and set(diag[iset]["stuck_or_clipped"]) == set(STATES)
    # the paper's p sub-model reads p alone (no input): its free run settles on a constant while the
    # plant rolls, and the flag says so; with the paper's set as premises on the backbone over every
    # signal, and with the extended set (inputs in every sub-model), nothing sticks
    assert diag["paper-regressors"]["stuck_or_clipped"]["p"]["stuck"]
    for iset in ("paper", "extended"):
        assert not any(v["stuck"] for v in diag[iset]["stuck_or_clipped"].values()), iset
    tables = (out / "tables.md").read_text()
    assert "**the paper**" in tables and "0.0204" in tables  # the paper's Table 3 q beside ours
    # Tables 3-5 keep the paper's structure beside ours: every table has rows of both input sets
    for block in tables.split("### ")[1:6]:
        assert "| paper-regressors set" in block and "| paper set" in block and "| extended set" in block, block[:80]
    assert (out / "fig09_offline_free_run.png").stat().st_size > 10_000
    r = runner.invoke(app, ["identify-paper", "--out", str(out), "--quick"])
    assert r.exit_code == 2 and "--force" in r.output


@pytest.mark.parametrize("flag, expected", [([], False), (["--local-linear"], True)])
def test_identify_local_linear_flag_reaches_the_identifier(tmp_path, monkeypatch, flag, expected):
    import hnfn_auv.ident.from_logs as from_logs
    from hnfn_auv.ident.logs import LogError

    seen = {}

    def recording_identify_log(log, **kwargs):
        seen.update(kwargs)
        raise LogError("stopped after the call was recorded")

    monkeypatch.setattr(from_logs, "identify_log", recording_identify_log)
    data = _synthetic_log(tmp_path / "log.csv", n=200, irregular=False)
    r = runner.invoke(app, ["identify", "--data", str(data), "--inputs", "cmd", "--outputs", "speed", "--time", "time",
                            "--out", str(tmp_path / "out"), *flag])
    assert r.exit_code == 2 and "stopped after the call was recorded" in r.output
    assert seen["local_linear"] is expected
