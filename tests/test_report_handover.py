"""The comparison section says where the supervisor handed over to the PID (report/comparison.py)."""

from hnfn_auv.report.comparison import hand_over_text


def _run(ctl, cond, seed, n):
    return {"controller": ctl, "condition": cond, "seed": seed, "hand_overs": n, "hand_backs": 0}


def test_hand_overs_named_per_controller_and_condition():
    runs = ([_run("hnfn_mpc", "strong_current", s, 1) for s in range(3)]
            + [_run("hnfn_mpc", "nominal", s, 0) for s in range(3)]
            + [_run("hnfn_2dof", "strong_current", 0, 2), _run("hnfn_2dof", "strong_current", 1, 0)]
            + [{"controller": "pid", "condition": "nominal", "seed": 0}])
    t = hand_over_text(runs)
    assert "hnfn_mpc in strong_current: 3 of 3 runs (3 hand-overs)" in t
    assert "hnfn_2dof in strong_current: 1 of 2 runs (2 hand-overs)" in t
    assert "none in the other 3 supervised runs" in t
    assert "pid" not in t.split("(")[1].split(")")[0]  # the unsupervised PID is not listed as supervised


def test_no_hand_over_and_unsupervised():
    assert "in none of the 2 supervised runs" in hand_over_text([_run("hnfn_mpc", "nominal", 0, 0), _run("hnfn_mpc", "nominal", 1, 0)])
    assert hand_over_text([{"controller": "pid", "condition": "nominal"}]) == ""


def test_tuning_text_says_what_the_evaluations_flew():
    """The report's tuning sentence follows the run's settings: the robust objective's perturbed plant (its
    numbers from TUNING_PERTURBATION) and the warm start are stated when on, the nominal plant alone when off."""
    from hnfn_auv.report.comparison import tuning_plant_text
    from hnfn_auv.sim.comparison import ComparisonConfig

    robust = tuning_plant_text(ComparisonConfig())
    assert "perturbed plant" in robust and "two closed-loop runs" in robust
    assert "(-4, 0, -5) mm" in robust and "-25 %" in robust and "M x0.7" in robust and "N x0.7" in robust
    assert "tuned earlier on the nominal plant" in robust
    plain = tuning_plant_text(ComparisonConfig(robust_tuning=False, warm_start=False))
    assert plain == "each evaluation one closed-loop run with the nominal plant"
