"""The fair comparison's statistics, conditions and its one tuner."""

import math

import numpy as np
import pytest

from hnfn_auv.sim import comparison as C


def test_mean_ci_is_the_student_t_interval():
    v = [1.0, 2.0, 3.0, 4.0]
    r = C.mean_ci(v)
    h = 3.182446305284263 * np.std(v, ddof=1) / 2.0  # t(0.975, 3)
    assert r["mean"] == pytest.approx(2.5) and r["ci95"] == pytest.approx([2.5 - h, 2.5 + h]) and r["n"] == 4
    assert C.mean_ci([None, float("nan")])["mean"] is None


def test_paired_ratio_is_the_geometric_mean_of_per_seed_ratios():
    pid = [2.0, 4.0, 8.0]
    other = [1.0, 2.0, 4.0]  # every seed exactly 2x better: no spread
    r = C.ratio_ci(pid, other)
    assert r["mean"] == pytest.approx(2.0) and r["ci95"] == pytest.approx([2.0, 2.0])
    r = C.ratio_ci([1.0, 1.0, 1.0, 1.0], [0.5, 1.0, 2.0, 1.0])
    assert r["mean"] == pytest.approx(1.0) and r["ci95"][0] < 1.0 < r["ci95"][1]


def _runs(cond, kind, values, completed=True):
    return [{"condition": cond, "controller": kind, "seed": s, "completed": completed,
             **{m: v for m in C.COMPARISON_METRICS}} for s, v in enumerate(values)]


def test_summarise_layout_and_goal():
    cfg = C.ComparisonConfig(seeds=3, conditions=("nominal",), controllers=("pid", "hnfn_mpc", "hnfn_2dof"))
    runs = _runs("nominal", "pid", [3.0, 3.3, 2.7]) + _runs("nominal", "hnfn_mpc", [1.0, 1.1, 0.9]) \
        + _runs("nominal", "hnfn_2dof", [2.9, 3.5, 2.6])
    s = C.summarise(runs, cfg)
    e = s["nominal"]["hnfn_mpc"]
    assert set(C.COMPARISON_METRICS) <= set(e) and e["ratio_to_pid"]["pitch_rmse_deg"]["mean"] == pytest.approx(3.0)
    assert "ratio_to_pid" not in s["nominal"]["pid"]
    g = C.goal_check(s)
    assert g["controllers"]["hnfn_mpc"]["met"] and not g["controllers"]["hnfn_2dof"]["met"] and g["met"]
    # a controller that stops early on a seed fails the goal even if its other seeds are better
    runs2 = runs[:3] + _runs("nominal", "hnfn_mpc", [1.0, 1.1]) + _runs("nominal", "hnfn_mpc", [None], completed=False)
    runs2[-1]["seed"] = 2
    s2 = C.summarise(runs2, cfg)
    assert s2["nominal"]["hnfn_mpc"]["completed"] == 2 and not C.goal_check(s2)["met"]


def test_conditions_change_the_plant_not_the_reference():
    cfg = C.ComparisonConfig(duration=30.0)
    nom = C.condition_scenario("nominal", 0, cfg)
    pump = C.condition_scenario("pump_x0.4", 0, cfg)
    assert {(f.input, f.gain) for f in pump.faults} == {("M", 0.4), ("N", 0.4)}
    assert pump.seed == nom.seed and pump.path == nom.path and pump.duration == 30.0
    assert C.condition_scenario("nominal", 1, cfg).seed != nom.seed
    assert C.condition_scenario("damping_minus_50pct", 0, cfg).damping_variation_pct == -50.0
    noisy = C.condition_scenario("noise_5pct", 0, cfg)
    assert noisy.sensors.velocity_noise == pytest.approx(0.04) and noisy.sensors.velocity_period == nom.sensors.velocity_period
    with pytest.raises(ValueError, match="unknown condition"):
        C.condition_scenario("calm_sea", 0, cfg)


def test_every_controller_gets_the_same_tuner_and_budget(monkeypatch):
    """tune_for_comparison: the same objective (the tuning path's closed-loop cost) and evaluations."""
    seen = []

    def fake_objective(cfg):
        def obj(ctrl):
            seen.append(ctrl)
            return float(np.sum((np.asarray(ctrl) - 0.3) ** 2))
        return obj

    monkeypatch.setattr(C, "comparison_objective", fake_objective)
    cfg = C.ComparisonConfig(pop_size=6, generations=4)
    res = C.tune_for_comparison(lambda x: x, np.zeros(2), -np.ones(2), np.ones(2), cfg, name="toy")
    assert res.n_evals == cfg.evaluations == 25 == len(seen)  # CMA-ES: the start + 6 x 4
    assert res.cost < res.initial_cost and res.provenance["tuning_scenario"] == "compare-tuning"
    assert res.provenance["evaluations"] == 25 and res.provenance["search"] == "cma-es"
    rec = C.tuning_record(res)
    assert len(rec["history"]) == 25 and rec["history"][0] == res.initial_cost and min(rec["history"]) == res.cost


def test_the_comparisons_cost_scales_pitch_and_yaw_to_the_planned_reference():
    """Every compared controller is tuned with J at the comparison's angle scales (0.25°, 2°): the
    pitch term of J is (RMSE / 0.25°)², 400× its weight at the default 5°."""
    from hnfn_auv.sim.cost import closed_loop_cost
    from hnfn_auv.sim.runner import run_closed_loop

    cfg = C.ComparisonConfig.quick(tuning_duration=20.0)
    obj = C.comparison_objective(cfg).parts[0]  # the nominal plant's part of the robust objective
    assert obj.angle_scales_deg == C.COMPARISON_ANGLE_SCALES_DEG == (0.25, 2.0)
    assert "e_theta/0.25deg" in C.comparison_cost_description() and "e_psi/2deg" in C.comparison_cost_description()
    robust = C.comparison_cost_description(cfg)  # the perturbation in words, as the report prints it (no raw dict)
    assert C.tuning_perturbation_text() in robust and "{" not in robust and "e_theta/0.25deg" in robust
    assert robust.count("J = ") == 1
    res = run_closed_loop(obj.scenario, "pid", progress=False, vehicle=obj.vehicle)
    ep, ey = (np.asarray(res.columns[k], dtype=float) for k in ("pitch_error", "yaw_error"))
    ms = lambda e, s: float(np.mean((e[np.isfinite(e)] / math.radians(s)) ** 2))  # noqa: E731
    diff = closed_loop_cost(res, angle_scales_deg=(0.25, 2.0)) - closed_loop_cost(res)
    assert diff == pytest.approx(ms(ep, 0.25) - ms(ep, 5.0) + ms(ey, 2.0) - ms(ey, 10.0), rel=1e-9)
    assert ms(ep, 0.25) > 0
