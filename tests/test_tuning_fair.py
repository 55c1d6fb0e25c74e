"""The comparison's one tuner: it finds a known optimum within its budget, every tuned controller
gets the same number of closed-loop evaluations (counted), and tuning flies only the tuning path."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from hnfn_auv.control.tuning import TuningBudget, tune_controller
from hnfn_auv.sim import comparison as C

SHIPPED_MODEL = str(resources.files("hnfn_auv.control") / "data" / "hnfn-unsw-extended.json")

# a 9-parameter problem like the PID's (nine log gains in a box of about four decades): a separable
# quadratic with weights 1..3 and its minimum 1.0 at X_STAR, the start at the centre of the box
LO, HI = -2.0 * np.ones(9), 2.0 * np.ones(9)
X_STAR = np.array([1.6, -0.5, 0.3, 1.2, -1.1, 0.0, 0.8, -1.5, 0.5])
W = np.linspace(1.0, 3.0, 9)


def quadratic(x) -> float:
    return 1.0 + float(np.sum(W * (np.asarray(x, dtype=float) - X_STAR) ** 2))


@pytest.mark.parametrize("seed", range(4))
def test_the_comparisons_tuner_reaches_a_known_optimum_within_its_budget(seed):
    """With the comparison's own budget (CMA-ES, cfg.evaluations = 241 runs) the excess cost over the
    optimum falls below 5 % of the start's on every seed (measured 0.2-3.7 % on seeds 0-7); the
    earlier procedure (DE, 8 x 8 = 64 runs) stays above 40 % (measured 29-78 %)."""
    cfg = C.ComparisonConfig(tuning_seed=seed)
    res = tune_controller(lambda x: x, quadratic, np.zeros(9), LO, HI, cfg.budget())
    start = quadratic(np.zeros(9)) - 1.0
    assert res.n_evals == cfg.evaluations == res.values.size
    assert res.cost - 1.0 < 0.05 * start
    assert np.max(np.abs(res.x - X_STAR)) < 0.15 * (HI - LO)[0]
    assert res.cost == quadratic(res.x) == res.history[-1] == res.values.min()
    old = tune_controller(lambda x: x, quadratic, np.zeros(9), LO, HI,
                          TuningBudget(pop_size=8, generations=7, method="de", seed=seed))
    assert old.n_evals == 64 and old.cost - 1.0 > 0.40 * start


def test_cma_es_is_seeded_and_leaves_the_global_random_state_alone():
    b = C.ComparisonConfig(pop_size=4, generations=3).budget()
    np.random.seed(5)
    before = np.random.random()
    np.random.seed(5)
    r1 = tune_controller(lambda x: x, quadratic, np.zeros(9), LO, HI, b)
    assert np.random.random() == before
    r2 = tune_controller(lambda x: x, quadratic, np.zeros(9), LO, HI, b)
    np.testing.assert_array_equal(r1.values, r2.values)
    assert r1.values[0] == quadratic(np.zeros(9)) and np.all(np.diff(r1.history) <= 0)


def _tiny(**kw) -> C.ComparisonConfig:
    return C.ComparisonConfig.quick(tuning_duration=10.0, pop_size=3, generations=2, **kw)


def test_every_tuned_kind_spends_the_same_counted_evaluations(monkeypatch):
    """PID, HNFN stage 2, 2-DOF and MPC: the objective is called exactly cfg.evaluations times for
    each (counted at the objective, not read from the configuration), and each record says so."""
    from hnfn_auv.control.base import read_controller_file

    calls: list[str] = []
    rng = np.random.default_rng(0)

    def counting_objective(cfg):
        def obj(ctrl):
            calls.append(type(ctrl).__name__)
            return float(rng.uniform(1.0, 2.0))
        return obj

    monkeypatch.setattr(C, "comparison_objective", counting_objective)
    cfg = _tiny()
    base, _ = read_controller_file("pid-default")
    counts, records = {}, {}
    for kind in ("pid", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc"):
        calls.clear()
        if kind == "pid":
            pid = C._tune_pid(cfg, base)
            rec = pid
        elif kind == "hnfn_fixed":
            rec = C._tune_hnfn(cfg, pid["config"])["stage2"]
        else:
            rec = C._tune_model_based(cfg, kind, SHIPPED_MODEL)
        counts[kind], records[kind] = list(calls), rec
    assert cfg.evaluations == 7
    for kind, seen in counts.items():
        assert len(seen) == 7 == records[kind]["evaluations"] == len(records[kind]["history"]), kind
    assert {k: set(v) for k, v in counts.items()} == {"pid": {"PIDAutopilot"}, "hnfn_fixed": {"HNFNAutopilot"},
                                                      "hnfn_2dof": {"HNFN2DOF"}, "hnfn_mpc": {"HNFNMPC"}}


def test_tuning_flies_only_the_tuning_path_on_its_two_plants(monkeypatch):
    """Every closed-loop run of the tuning (the PID's, stage 1's training run, the HNFN's stage 2, a
    model-based controller's) flies the tuning scenario, its own path and seed, never a test condition
    or a test seed: each evaluation on the nominal plant and on the perturbed plant, whose changes
    are none of a test condition's."""
    import hnfn_auv.sim.cost as cost_mod
    import hnfn_auv.sim.runner as runner_mod
    from hnfn_auv.control.base import read_controller_file

    flown = []
    real = runner_mod.run_closed_loop

    def recording(scenario, *a, **kw):
        flown.append(scenario)
        return real(scenario, *a, **kw)

    monkeypatch.setattr(cost_mod, "run_closed_loop", recording)
    monkeypatch.setattr(runner_mod, "run_closed_loop", recording)
    cfg = C.ComparisonConfig.quick(tuning_duration=10.0, pop_size=2, generations=1)
    base, _ = read_controller_file("pid-default")
    C.tune_task({"kind": "pid+hnfn", "cfg": cfg.model_dump(mode="json"), "pid_base": base})
    C.tune_task({"kind": "hnfn_2dof", "cfg": cfg.model_dump(mode="json"), "identifier": SHIPPED_MODEL})
    # PID, stage 2, 2-DOF: two plants per evaluation; and stage 1's training run (nominal)
    assert len(flown) == 2 * 3 * cfg.evaluations + 1
    tuning = C.tuning_scenario(cfg).model_dump()
    perturbed = C.perturbed_tuning_scenario(cfg).model_dump()
    kinds = [("nominal" if sc.model_dump() == tuning else "perturbed" if sc.model_dump() == perturbed else "other")
             for sc in flown]
    assert kinds.count("other") == 0 and kinds.count("perturbed") == 3 * cfg.evaluations
    p = C.perturbed_tuning_scenario(cfg)
    plant = ("faults", "damping_variation_pct", "hydro_variation_pct", "cg_shift", "current", "sensors")
    nominal_sc = C.tuning_scenario(cfg)
    assert p.path == nominal_sc.path and p.seed == nominal_sc.seed and p.duration == nominal_sc.duration
    assert p.current == nominal_sc.current and p.sensors == nominal_sc.sensors  # current and noise: nominal
    test_nominal = C.condition_scenario("nominal", 0, cfg)
    for cond in C.CONDITIONS:  # the perturbed plant has none of a test condition's changes
        t = C.condition_scenario(cond, 0, cfg)
        changed = [f for f in plant if getattr(t, f) != getattr(test_nominal, f)]
        assert len(changed) == (cond != "nominal"), cond
        assert all(getattr(p, f) != getattr(t, f) for f in changed), cond
    sc = flown[0]
    assert sc.name == "compare-tuning" and not sc.faults and sc.damping_variation_pct == 0 == sc.hydro_variation_pct
    assert sc.current.model_dump() == type(sc.current)().model_dump() and tuple(sc.cg_shift) == (0.0, 0.0, 0.0)
    tests = [C.condition_scenario(c, s, cfg) for c in C.CONDITIONS for s in range(C.ComparisonConfig().seeds)]
    assert all(sc.seed != t.seed and sc.path != t.path for t in tests)


def test_the_robust_objective_is_the_mean_over_the_two_plants():
    """comparison_objective: J on the nominal plant and J on the perturbed plant, averaged; each part
    equals its scenario's own J; robust_tuning=False gives the nominal J alone."""
    from hnfn_auv.control.base import ControllerContext, read_controller_file
    from hnfn_auv.control.pid import pid_from_config
    from hnfn_auv.sim.cost import closed_loop_cost
    from hnfn_auv.sim.runner import run_closed_loop

    cfg = C.ComparisonConfig.quick(tuning_duration=15.0)
    obj = C.comparison_objective(cfg)
    base, _ = read_controller_file("pid-default")
    ctx, veh = C._context(C.tuning_scenario(cfg))
    pid = pid_from_config({k: v for k, v in base.items() if k != "provenance"}, ctx, "<test>")
    j = obj(pid)
    by_hand = [closed_loop_cost(run_closed_loop(sc, pid, progress=False, vehicle=veh, metrics=False),
                                angle_scales_deg=C.COMPARISON_ANGLE_SCALES_DEG)
               for sc in (C.tuning_scenario(cfg), C.perturbed_tuning_scenario(cfg))]
    assert obj.last == pytest.approx(by_hand, rel=1e-12) and j == pytest.approx(np.mean(by_hand), rel=1e-12)
    assert by_hand[1] != pytest.approx(by_hand[0], rel=1e-3)  # the perturbation changes the flight
    nominal_only = C.comparison_objective(cfg.model_copy(update={"robust_tuning": False}))
    assert nominal_only(pid) == pytest.approx(by_hand[0], rel=1e-12)


def test_tunings_sharing_an_executor_give_the_serial_result(tmp_path):
    """prepare_controllers on an executor (each model-based search in a thread sending its generations
    to the executor, the PID and HNFN as one task) tunes exactly what the serial path tunes."""
    from pathlib import Path

    from hnfn_auv.control.base import read_controller_file
    from hnfn_auv.sim.executor import Executor

    cfg = C.ComparisonConfig.quick(tuning_duration=8.0, pop_size=2, generations=1)
    base, _ = read_controller_file("pid-default")
    serial = C.prepare_controllers(tmp_path, Path(SHIPPED_MODEL), base, cfg, executor=None)
    (tmp_path / "ex").mkdir()
    with Executor(workers=1) as ex:
        shared = C.prepare_controllers(tmp_path / "ex", Path(SHIPPED_MODEL), base, cfg, executor=ex)
    assert serial["missing"] == shared["missing"] == {}
    for kind in ("pid", "hnfn_2dof", "hnfn_mpc"):
        assert shared[kind]["history"] == serial[kind]["history"] and len(shared[kind]["history"]) == cfg.evaluations, kind
    assert shared["hnfn"]["stage2"]["history"] == serial["hnfn"]["stage2"]["history"]
    assert shared["pid"]["config"]["pitch"] == serial["pid"]["config"]["pitch"]


def test_every_tuned_controller_starts_from_its_nominal_tuned_settings(monkeypatch):
    """warm_start: the PID's, 2-DOF's and MPC's first evaluation is the shipped start
    (control/data/comparison-start.json); without it the defaults (pid_base, the settings' defaults)."""
    from hnfn_auv.control.base import read_controller_file
    from hnfn_auv.control.model_based import TwoDOFSettings
    from hnfn_auv.control.mpc import MPCSettings

    first: dict[str, object] = {}

    def objective(cfg):
        def obj(ctrl):
            first.setdefault(type(ctrl).__name__, ctrl)
            return 1.0
        return obj

    monkeypatch.setattr(C, "comparison_objective", objective)
    base, _ = read_controller_file("pid-default")
    for warm in (True, False):
        first.clear()
        cfg = _tiny().model_copy(update={"warm_start": warm})
        C._tune_pid(cfg, base)
        for kind in ("hnfn_2dof", "hnfn_mpc"):
            C._tune_model_based(cfg, kind, SHIPPED_MODEL)
        pid, two, mpc = first["PIDAutopilot"], first["HNFN2DOF"], first["HNFNMPC"]
        start = {k: C.tuning_start(k, cfg.model_copy(update={"warm_start": True})) for k in ("pid", "hnfn_2dof", "hnfn_mpc")}
        want_pid = start["pid"] if warm else base
        assert pid.pitch.kp == pytest.approx(want_pid["pitch"]["kp"], rel=1e-9), warm
        want_two = TwoDOFSettings.model_validate(start["hnfn_2dof"]) if warm else TwoDOFSettings()
        want_mpc = MPCSettings.model_validate(start["hnfn_mpc"]) if warm else MPCSettings()
        np.testing.assert_allclose(two.settings.tunable_vector(), want_two.tunable_vector(), rtol=1e-9)
        np.testing.assert_allclose(mpc.settings.tunable_vector(), want_mpc.tunable_vector(), rtol=1e-9)
    assert C.tuning_start("pid", _tiny().model_copy(update={"warm_start": False})) is None
