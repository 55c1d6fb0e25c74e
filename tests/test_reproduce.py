"""`hnfn-auv reproduce`: staged outputs, interruption and --resume, bad input, the quick end-to-end run."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from hnfn_auv.cli import app
from hnfn_auv.report.reproduction import run_reproduction
from hnfn_auv.sim import experiments
from hnfn_auv.sim.experiments import ExperimentConfig
from hnfn_auv.sim.reproduce import ReproduceError


def tiny_config(**kw) -> ExperimentConfig:
    from hnfn_auv.sim.comparison import ComparisonConfig

    cmp = ComparisonConfig.quick(seeds=2, duration=20.0, tuning_duration=20.0, generations=0, workers=1,
                                 conditions=("nominal", "pump_x0.4"), controllers=("pid", "hnfn_fixed", "hnfn_adaptive"))
    base = dict(de_pop_size=4, de_generations=0, test_duration=30.0, tuning_duration=100.0, reference_duration=20.0,
                n_references=1, conditions=("nominal",), comparison=cmp)
    base.update(kw)
    return ExperimentConfig.quick_config(**base)


def test_interrupted_run_keeps_finished_stages_and_resume_continues(tmp_path, monkeypatch):
    out = tmp_path / "run"
    cfg = tiny_config()
    real = experiments.record_training_data

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "record_training_data", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_reproduction(out, config=cfg, progress=False)
    st = out / "stages"
    state = json.loads((st / "state.json").read_text())
    assert state["done"] == {"identification": True, "pid_tuning": True}
    assert (st / "identifier.json").exists() and (st / "pid.json").exists()
    assert not (st / "training.npz").exists()

    # without --resume an earlier run is never overwritten
    with pytest.raises(ReproduceError, match="holds an earlier run; pass --resume"):
        run_reproduction(out, config=cfg, progress=False, resume=False, force=False)
    # other settings cannot continue it
    with pytest.raises(ReproduceError, match="other settings"):
        run_reproduction(out, config=tiny_config(de_pop_size=5), progress=False, resume=True)

    # finished stages are not run again
    def must_not_run(*a, **k):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(experiments, "record_training_data", real)
    monkeypatch.setattr(experiments, "run_identification", must_not_run)
    monkeypatch.setattr(experiments, "tune_pid_baseline", must_not_run)
    res = run_reproduction(out, config=cfg, progress=False, resume=True)
    assert set(res["control"]["nominal"]) == {"hnfn_adaptive", "hnfn_fixed", "pid"}
    assert (out / "report.html").exists() and (out / "results.json").exists()
    state = json.loads((st / "state.json").read_text())
    assert all(state["done"].get(s) for s in ("training_data", "generation", "control", "comparison", "report"))
    # the comparison's layout: condition -> controller -> metric {mean, ci95}, ratio_to_pid
    comp = res["comparison"]
    assert set(comp) == {"nominal", "pump_x0.4"}
    for cond in comp:
        assert set(comp[cond]) == {"pid", "hnfn_fixed", "hnfn_adaptive"}
        for kind, e in comp[cond].items():
            for m in ("pitch_rmse_deg", "yaw_rmse_deg", "cross_track_rmse_m", "depth_rmse_m", "effort", "saturation_fraction"):
                assert set(e[m]) >= {"mean", "ci95"} and len(e[m]["ci95"]) == 2
                if kind != "pid":
                    r = e["ratio_to_pid"][m]
                    assert r["mean"] is None or r["ci95"][0] is None or r["ci95"][0] <= r["mean"] <= r["ci95"][1]
    assert comp["nominal"]["pid"]["pitch_rmse_deg"]["mean"] > 0
    tun = res["comparison_details"]["tuning"]
    assert res["comparison_details"]["budget"]["evaluations"] == 1 == tun["pid"]["evaluations"] == len(tun["pid"]["history"])
    assert tun["hnfn_fixed"]["evaluations"] == 1 == len(tun["hnfn_fixed"]["history"])
    # the generated controllers can be flown again from their controller files
    from hnfn_auv.control.base import ControllerContext, load_controller

    ap = load_controller(st / "hnfn_adaptive.toml", ControllerContext())
    assert ap.adaptation.enabled and ap.name == "hnfn_adaptive"
    # by default the adaptive controller carries the extended set's identifier (measured attitude), stage 2
    # simulated the paper's input set's model; both identifiers are kept
    assert cfg.identifier_input_set == "extended" and cfg.stage2_input_set == "paper"
    assert 'identifier = "identifier_extended.json"' in (st / "hnfn_adaptive.toml").read_text()
    # (the extended set chooses on data set 2 whether it uses the measured attitude: docs/identification.md)
    assert ap.identifier.aux_names in ((), ("phi", "theta")) and (st / "identifier_paper.json").exists()
    gen = res["generation"]
    assert gen["identifier_input_set"] == "extended" and gen["stage2"]["search"] == "gains"
    assert gen["stage2"]["evaluations"] == cfg.budget
    assert not load_controller(st / "hnfn_fixed.toml", ControllerContext()).adaptation.enabled
    # the generated structures are reported like the paper's Tables 6-8
    s = res["structures"]["pitch"]
    assert s["paper"]["n_rules"] == 3 and len(s["ours"]["centres_e"]) == s["ours"]["n_rules"] >= 1


def test_reproduce_cli_bad_input(tmp_path):
    runner = CliRunner()

    def text(r):
        return " ".join(r.output.split())

    f = tmp_path / "afile"
    f.write_text("x")
    r = runner.invoke(app, ["reproduce", "--out", str(f), "--quick", "--no-progress"])
    assert r.exit_code == 2 and "exists and is not a folder" in text(r)
    d = tmp_path / "d"
    d.mkdir()
    (d / "other.txt").write_text("user data")
    r = runner.invoke(app, ["reproduce", "--out", str(d), "--quick", "--no-progress"])
    assert r.exit_code == 2 and "not empty" in text(r)
    r = runner.invoke(app, ["reproduce", "--out", str(d), "--resume", "--force", "--no-progress"])
    assert r.exit_code == 2 and "either --resume or --force" in text(r)
    assert (d / "other.txt").read_text() == "user data"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One `reproduce --quick` for the end-to-end checks and the browser check."""
    out = tmp_path_factory.mktemp("quick") / "q"
    r = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--quick", "--no-progress"])
    return out, r


@pytest.mark.slow
def test_reproduce_quick_end_to_end(quick_run):
    out, r = quick_run
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    for cond in ("offline", "online", "noise_5pct", "hydro_plus_25pct", "hydro_plus_50pct"):
        assert set(res["identification"][cond]) <= {"one_step", "sspm", "free_run"}
        for row in res["identification"][cond].values():
            assert set("uvwpqr") <= set(row)
    assert set(res["identification"]["offline"]) == {"one_step", "sspm", "free_run"}
    for cond in ("nominal", "hydro_plus_10pct", "noise_current", "hydro_plus_50pct", "thrust_loss"):
        for kind in ("hnfn_adaptive", "hnfn_fixed", "pid"):
            m = res["control"][cond][kind]
            assert {"pitch_rmse_deg", "yaw_rmse_deg", "cross_track_rmse_m", "depth_rmse_m", "effort"} <= set(m)
            assert m["completed"] is True and m["pitch_rmse_deg"] > 0
    assert res["paper"]["control"]["nominal"]["hnfn_adaptive"]["pitch_rmse_deg"] == 0.0592
    assert set(res["timing_s"]) >= {"identification", "pid_tuning", "generation", "control", "total"}
    assert "numba" in res["versions"]
    # the adaptation ran and was guarded on the adaptive runs only
    st = res["adaptation_stats"]["nominal"]
    assert st["pitch"]["updates"] > 0
    chk = res["adaptation_check"]["runs"]
    assert set(chk) == {"generated", "detuned_x0.3"}
    assert set(chk["generated"]) == {"fixed", "adaptive", "adaptive_rates_x5"}
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4
    assert not re.search(r'(src|href)="(http|//)', html)
    assert "Table 9" in html and "paper: hnfn_adaptive" in html and "id=\"summary\"" in html


@pytest.mark.slow
def test_report_renders_in_chromium_with_the_verdict_on_the_first_screen(quick_run, tmp_path):
    """Headless Chromium renders report.html without console errors; the summary table is in the first screen."""
    from browser import render_report

    out, r = quick_run
    assert r.exit_code == 0, r.output
    shot = render_report(out / "report.html", tmp_path)
    assert shot.console_errors == [], shot.console_errors
    assert shot.summary_top is not None, shot.log
    assert 0 <= shot.summary_top < shot.viewport_height
    assert shot.first_verdict_bottom is not None and shot.first_verdict_bottom <= shot.viewport_height
    # the screenshot itself shows a verdict cell (pass green or fail red) in the first screen
    assert shot.verdict_pixels > 200, f"no pass/fail cell colour in {shot.png}"
