"""The fair controller comparison: one objective and budget, conditions that hurt fixed gains, seeds.

Beside the paper's own setup (:mod:`hnfn_auv.sim.experiments`, kept as the paper describes it), this
experiment asks whether a controller is better than a well-tuned PID, and by how much:

- **Reference**: the seeded zig-zag of ``compare-zigzag`` (turns of 45-110°, a constant 5° descent),
  flown on a planned, rate- and acceleration-limited reference (:mod:`hnfn_auv.guidance.reference`)
  that every controller can follow; the angle errors are measured against that plan, which does not
  depend on the controller.
- **Tuning**: every tuned controller goes through :func:`tune_for_comparison`: the same cost
  (:func:`hnfn_auv.sim.cost.closed_loop_cost` with the angle scales :data:`COMPARISON_ANGLE_SCALES_DEG`), the same number of closed-loop evaluations, on the
  tuning path ``compare-tuning`` (never a test path), J averaged over the nominal plant and one perturbed
  plant that no test condition has (:data:`TUNING_PERTURBATION`). The PID tunes its nine
  gains; the HNFN its stage-2 factors (stage 1 from the tuned PID's data on the tuning path, as in
  the paper); the model-based controllers their tunable vectors.
- **Conditions** (:data:`CONDITIONS`): nominal, pump effectiveness ×0.4, damping −50 %, a
  centre-of-gravity shift, 30 % thrust loss, +50 % hydrodynamic coefficients, a strong current and
  5 % sensor noise; each flown on ``seeds`` seeds (the seed draws the path, the sensor noise and the
  current; the same seeds for every controller and condition).
- **Statistics** (:func:`summarise`): per condition and controller the mean and 95 % confidence
  interval (Student t) of each metric over the seeds, and the paired ratio PID / controller per
  seed: its geometric mean and the 95 % interval of that mean (t interval of the log ratios).

The seed sweep runs on :class:`hnfn_auv.sim.executor.Executor` (every core); each run is a plain
task (:func:`fly_task`) that rebuilds its controller from the files in the stage folder.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hnfn_auv.sim.scenario import Scenario, load_scenario

__all__ = [
    "COMPARISON_ANGLE_SCALES_DEG",
    "COMPARISON_CONTROLLERS",
    "COMPARISON_METRICS",
    "CONDITIONS",
    "PAPER_RATIOS",
    "ComparisonConfig",
    "condition_scenario",
    "tuning_scenario",
    "perturbed_tuning_scenario",
    "tuning_perturbation_text",
    "TUNING_PERTURBATION",
    "comparison_objective",
    "tune_for_comparison",
    "tuning_record",
    "prepare_controllers",
    "fly_task",
    "sweep_tasks",
    "summarise",
    "mean_ci",
    "ratio_ci",
]

COMPARISON_CONTROLLERS = ("pid", "hnfn_adaptive", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc")
COMPARISON_METRICS = ("pitch_rmse_deg", "yaw_rmse_deg", "cross_track_rmse_m", "depth_rmse_m", "effort",
                      "saturation_fraction")
#: further per-run numbers kept in the run files (not in results.json["comparison"])
EXTRA_METRICS = ("pitch_rmse_turn_deg", "pitch_rmse_straight_deg", "yaw_rmse_turn_deg", "yaw_rmse_straight_deg",
                 "along_track_rmse_m", "delta_u", "turn_fraction", "wall_time_s")
#: The paper's claimed ratio PID / adaptive HNFN on its square path (§4.6: pitch 4.61° vs 0.572°,
#: yaw 10.35° vs 5.1°).
PAPER_RATIOS = {"pitch_rmse_deg": 4.61 / 0.572, "yaw_rmse_deg": 10.35 / 5.1}

#: condition -> scenario fields changed from the base scenario (inputs named as on the UNSW vehicle)
CONDITIONS: dict[str, dict[str, Any]] = {
    "nominal": {},
    "pump_x0.4": {"faults": [{"t": 0.0, "input": "M", "gain": 0.4}, {"t": 0.0, "input": "N", "gain": 0.4}]},
    "damping_minus_50pct": {"damping_variation_pct": -50.0},
    "cg_shift": {"cg_shift": (0.008, 0.0, 0.0)},
    "thrust_loss_30pct": {"faults": [{"t": 0.0, "input": "X", "gain": 0.7}]},
    "hydro_plus_50pct": {"hydro_variation_pct": 50.0},
    "strong_current": {"current": {"kind": "gauss_markov", "velocity_ned": (0.1, 0.28, 0.0), "sigma": (0.05, 0.05, 0.0),
                                   "tau": 150.0}},
    "noise_5pct": {"sensors": {"attitude_noise_deg": 0.5, "rate_noise_deg_s": 0.2, "velocity_noise": 0.04,
                               "depth_noise": 0.1, "position_noise": 0.5}},
}
CONDITION_TEXT = {
    "nominal": "nominal plant",
    "pump_x0.4": "pump effectiveness x0.4 (pitch and yaw moments)",
    "damping_minus_50pct": "every damping coefficient -50 %",
    "cg_shift": "centre of gravity 8 mm forward (a 2.4 N m nose-down trim moment, half the pump's limit)",
    "thrust_loss_30pct": "30 % thrust loss",
    "hydro_plus_50pct": "added mass and damping +50 %",
    "strong_current": "slowly varying current of about 0.3 m/s",
    "noise_5pct": ("sensor noise of 5 % of each channel's scale: 0.04 m/s (5 % of 0.8 m/s), 0.5 deg attitude, "
                   "0.2 deg/s rates; depth 0.1 m, position 0.5 m"),
}


#: Generations of the comparison's tuner (CMA-ES, 6 candidates each: 1 + 6 x 40 = 241 closed-loop runs per
#: tuned controller) [rule: fixed by the convergence measurement of docs/control.md, "One tuning objective and
#: budget for every tuned controller", before the comparison's test runs]
TUNING_GENERATIONS = 40


class ComparisonConfig(BaseModel):
    """Settings of the comparison (full run defaults; :meth:`quick` for the pipeline check)."""

    model_config = ConfigDict(extra="forbid")

    seeds: int = Field(10, ge=2)
    duration: float | None = Field(200.0, gt=0, description="s of each comparison run (None: the scenario's)")
    tuning_duration: float | None = Field(150.0, gt=0, description="s of the tuning path (None: the scenario's)")
    tuning_method: Literal["cma-es", "de"] = Field("cma-es", description="search of every tuned controller "
                                                   "(control/tuning.TuningBudget)")
    pop_size: int = Field(6, ge=2, description="candidates per generation of every tuned controller")
    generations: int = Field(TUNING_GENERATIONS, ge=0, description="generations; CMA-ES: evaluations = 1 + pop_size x "
                             "generations (the start included), DE: pop_size x (generations + 1)")
    sigma0: float = Field(0.2, gt=0, le=1, description="CMA-ES: first step, a fraction of each parameter's search range")
    warm_start: bool = Field(True, description="start every tuned controller's search from its settings tuned on the "
                             "nominal objective (control/data/comparison-start.json); False: from the defaults")
    robust_tuning: bool = Field(True, description="tune every controller on the mean of J on the nominal and the "
                                "perturbed plant (TUNING_PERTURBATION); False: the nominal plant only")
    tuning_seed: int = Field(0, ge=0, description="seed of the search (the same for every tuned controller)")
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    controllers: tuple[str, ...] = COMPARISON_CONTROLLERS
    base_scenario: str = "compare-zigzag"
    tuning_scenario: str = "compare-tuning"
    workers: int | None = Field(None, ge=1, description="processes of the seed sweep (None: every core)")
    keep_series: str = Field("nominal", description="condition whose first seed keeps its time series (figures)")

    @classmethod
    def quick(cls, **kw) -> "ComparisonConfig":
        base = dict(seeds=2, duration=90.0, tuning_duration=60.0, pop_size=4, generations=1)
        base.update(kw)
        return cls(**base)

    @property
    def evaluations(self) -> int:
        return self.budget().evaluations

    def budget(self):
        """The :class:`~hnfn_auv.control.tuning.TuningBudget` every tuned controller of the comparison gets."""
        from hnfn_auv.control.tuning import TuningBudget

        return TuningBudget(pop_size=self.pop_size, generations=self.generations, seed=self.tuning_seed,
                            method=self.tuning_method, sigma0=self.sigma0)


# --------------------------------------------------------------------------- scenarios


def comparison_seed(index: int) -> int:
    """The scenario seed of the index-th seed of the sweep (the same for every controller and condition)."""
    try:
        from hnfn_auv.sim.executor import run_seed
    except ImportError:  # pragma: no cover - before the executor module exists
        return 1000 + int(index)
    return int(run_seed("comparison", int(index)))


def condition_scenario(condition: str, seed_index: int, cfg: ComparisonConfig) -> Scenario:
    """The base scenario under ``condition`` with the seed of ``seed_index``."""
    from hnfn_auv.sim.scenario import scenario_from_dict

    if condition not in CONDITIONS:
        raise ValueError(f"comparison: unknown condition {condition!r}; known: {', '.join(CONDITIONS)}")
    base = load_scenario(cfg.base_scenario)
    d = base.model_dump(mode="python")
    d.update({k: v for k, v in CONDITIONS[condition].items() if k != "sensors"})
    if "sensors" in CONDITIONS[condition]:
        d["sensors"] = dict(d["sensors"], **CONDITIONS[condition]["sensors"])
    d["name"] = f"{base.name}[{condition}, seed {seed_index}]"
    d["seed"] = comparison_seed(seed_index)
    if cfg.duration is not None:
        d["duration"] = float(cfg.duration)
    d["sources"] = {}
    return scenario_from_dict(d, d["name"])


def tuning_scenario(cfg: ComparisonConfig) -> Scenario:
    sc = load_scenario(cfg.tuning_scenario)
    if cfg.tuning_duration is not None and cfg.tuning_duration < sc.duration:
        sc = sc.model_copy(update={"duration": float(cfg.tuning_duration)})
    return sc


#: The perturbed plant of the robust tuning objective (scenario fields, inputs named as on the UNSW
#: vehicle) [choice, fixed before any test run of this objective: one plant that differs from the
#: nominal one in the ways a fixed-gain or model-based controller has to cope with -- an unknown trim
#: moment, a changed restoring stiffness, changed hydrodynamics, weaker moment actuators -- each of a
#: sign or size that no test condition (:data:`CONDITIONS`) has: the centre of gravity 4 mm aft (a
#: 1.2 N m nose-up trim; the test shifts it 8 mm forward) and 5 mm up (BG 20 -> 15 mm, the pitch and
#: roll restoring stiffness -25 %; no test changes it), added mass and damping -25 % (the tests:
#: damping alone -50 %, both +50 %), the pitch and yaw moment effectiveness x0.7 (the test: x0.4); the
#: surge thrust, the current and the sensors nominal (the tests' thrust loss, current and noise are
#: not in it). Why a perturbed plant at all: tuned on the nominal plant alone, the MPC's weights on the
#: new plant model moved from the attitude errors to the model's cross-track prediction, which a
#: changed plant makes wrong (docs/control.md); a tuning that sees one changed plant rewards weights
#: that do not lean on the model's exactness. Why one: every evaluation then costs two runs.]
TUNING_PERTURBATION: dict[str, Any] = {
    "cg_shift": (-0.004, 0.0, -0.005),
    "hydro_variation_pct": -25.0,
    "faults": [{"t": 0.0, "input": "M", "gain": 0.7}, {"t": 0.0, "input": "N", "gain": 0.7}],
}


def tuning_perturbation_text() -> str:
    """:data:`TUNING_PERTURBATION` in words (the report's tuning sentence)."""
    p = TUNING_PERTURBATION
    cg = ", ".join(f"{1000 * c:g}" for c in p.get("cg_shift", ()))
    faults = ", ".join(f"{f['input']} x{f['gain']:g}" for f in p.get("faults", []))
    return (f"CG shift (x, y, z) = ({cg}) mm, added mass and damping {p.get('hydro_variation_pct', 0):+g} %, "
            f"moment effectiveness {faults}")


def perturbed_tuning_scenario(cfg: ComparisonConfig) -> Scenario:
    """The tuning path (same path, seed and duration) on the perturbed plant :data:`TUNING_PERTURBATION`."""
    from hnfn_auv.sim.scenario import scenario_from_dict

    sc = tuning_scenario(cfg)
    d = sc.model_dump(mode="python")
    d.update(TUNING_PERTURBATION)
    d["name"] = f"{sc.name}[perturbed]"
    return scenario_from_dict(d, d["name"])


#: The angle scales (pitch, yaw; degrees) of the comparison's cost J [choice]: about the errors a
#: tuned PID leaves on the planned reference (pitch ≈ 0.2°, yaw ≈ 2°), so each angle term is of order
#: one for the baseline and a given relative improvement in pitch is worth about as much as in yaw.
#: With the default scales (5°, 10°) pitch errors of 0.1° and 0.45° cost 0.0004 and 0.008 against a
#: total J of about 0.24: the tuner did not see pitch. The same J for every compared controller.
COMPARISON_ANGLE_SCALES_DEG = (0.25, 2.0)


def comparison_cost_description(cfg: ComparisonConfig | None = None) -> str:
    from hnfn_auv.sim.cost import cost_description

    text = cost_description(COMPARISON_ANGLE_SCALES_DEG)
    if cfg is not None and cfg.robust_tuning:
        text = (f"mean of J on the nominal plant and J on the perturbed plant ({tuning_perturbation_text()}) "
                f"(the same tuning path), with {text}")
    return text


def comparison_objective(cfg: ComparisonConfig) -> Callable[[Any], float]:
    """``objective(controller) -> J``: the closed-loop cost on the tuning path with the comparison's angle
    scales (:data:`COMPARISON_ANGLE_SCALES_DEG`); with ``cfg.robust_tuning`` (the default) the mean of J
    on the nominal plant and J on the perturbed plant (:func:`perturbed_tuning_scenario`), else J on
    the nominal plant. The same objective for every tuned controller."""
    from hnfn_auv.sim.cost import MeanObjective, ScenarioObjective, scenario_objective

    nominal = scenario_objective(tuning_scenario(cfg), angle_scales_deg=COMPARISON_ANGLE_SCALES_DEG)
    if not cfg.robust_tuning:
        return nominal
    # the perturbation is applied to the nominal vehicle by the runner (build_plant), as for a test condition
    perturbed = ScenarioObjective(perturbed_tuning_scenario(cfg), nominal.vehicle, COMPARISON_ANGLE_SCALES_DEG)
    return MeanObjective((nominal, perturbed))


def tune_for_comparison(build: Callable[[np.ndarray], Any], x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                        cfg: ComparisonConfig, progress: Callable[[int, float], None] | None = None, name: str = "",
                        map_fn: Callable = map):
    """Tune any controller the comparison's way: ``build(x)`` -> controller, searched over [lower, upper] from ``x0``.

    Same cost (J of :mod:`hnfn_auv.sim.cost` with the comparison's angle scales), same search and budget
    (``cfg.budget()``: CMA-ES, ``cfg.evaluations`` closed-loop runs, the start included), same tuning
    path and nominal plant for every controller. Returns a
    :class:`~hnfn_auv.control.tuning.TunedController`.
    """
    from hnfn_auv.control.tuning import tune_controller

    res = tune_controller(build, comparison_objective(cfg), x0, lower, upper, cfg.budget(), progress=progress,
                          description=comparison_cost_description(cfg), map_fn=map_fn)
    res.provenance.update(tuning_scenario=cfg.tuning_scenario, tuning_duration_s=tuning_scenario(cfg).duration,
                          controller=name, robust_tuning=cfg.robust_tuning)
    return res


def tuning_record(res) -> dict[str, Any]:
    """What the comparison keeps of a tuning (controllers.json, results.json): cost, start, counted
    evaluations, the search, and the cost of every evaluation in the order run (``history``)."""
    p = res.provenance
    return {"cost": res.cost, "initial_cost": res.initial_cost, "evaluations": res.n_evals,
            "method": p.get("method"), "search": p.get("search"), "pop_size": p.get("pop_size"),
            "generations": p.get("generations"), "seed": p.get("seed"),
            "history": [float(v) if math.isfinite(v) else None for v in np.asarray(res.values, dtype=float)]}


#: The PID's search box in the comparison (log10 of these gains): :data:`hnfn_auv.control.tuning.BOUNDS`
#: with the pitch and yaw proportional gains up to 1000 N m/rad instead of 100. [measured: on the planned
#: reference's sub-degree errors every tuning in the narrower box (14 of 14, DE, CMA-ES, Nelder-Mead,
#: Powell) put the pitch gain at 95-100, its edge, and most the yaw gain too; in the wider box the optima
#: found lie inside it (pitch 260-290, yaw 50-110); docs/control.md]
COMPARISON_PID_BOUNDS: dict[str, tuple[float, float]] = {"pitch.kp": (0.5, 1000.0), "yaw.kp": (0.5, 1000.0)}


#: The starts of the robust tuning [choice, after the first robust run (docs/control.md): from
#: ``pid-default`` (J 38.7 on the robust objective) the PID's 241 evaluations ended at J 1.16-1.45 over
#: three search seeds, worse than main's nominal-tuned PID on the same objective (1.29); every tuned
#: controller (PID, 2-DOF, MPC) therefore starts from its own settings tuned by the same tuner on the
#: nominal objective (241 evaluations, main a53907b), so the budget refines instead of searching from far
#: away. The HNFN's stage 2 starts from its stage 1, as before.]
START_FILE = "comparison-start.json"


def tuning_start(kind: str, cfg: ComparisonConfig) -> dict[str, Any] | None:
    """The settings ``kind`` starts its tuning from (None: its defaults / ``pid_base``)."""
    if not cfg.warm_start:
        return None
    from importlib import resources

    from hnfn_auv.io import read_json

    data = read_json(resources.files("hnfn_auv.control") / "data" / START_FILE)
    if kind not in data:
        raise ValueError(f"{START_FILE}: no start for {kind!r}")
    return dict(data[kind])


def _pid_bounds() -> dict[str, tuple[float, float]]:
    from hnfn_auv.control.tuning import BOUNDS

    return {**BOUNDS, **COMPARISON_PID_BOUNDS}


# --------------------------------------------------------------------------- controllers


def _context(sc: Scenario):
    from hnfn_auv.control.base import ControllerContext
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle(sc.vehicle)
    return ControllerContext.from_vehicle(veh, sc.control_period), veh


def _tune_pid(cfg: ComparisonConfig, pid_base: Mapping[str, Any]) -> dict[str, Any]:
    from hnfn_auv.control.pid import pid_from_config
    from hnfn_auv.control.tuning import GAIN_NAMES, config_from_vector, vector_from_config

    sc = tuning_scenario(cfg)
    ctx, _ = _context(sc)
    base = {k: v for k, v in pid_base.items() if k != "provenance"}
    start = tuning_start("pid", cfg)
    if start is not None:  # the gains of the start, the rest of the configuration from pid_base
        base = {**base, **{k: dict(start[k]) for k in ("surge", "pitch", "yaw")}}
    bounds = _pid_bounds()
    lo = np.log10([bounds[n][0] for n in GAIN_NAMES])
    hi = np.log10([bounds[n][1] for n in GAIN_NAMES])
    res = tune_for_comparison(lambda v: pid_from_config(config_from_vector(v, base), ctx, "<comparison pid>"),
                              vector_from_config(base, bounds), lo, hi, cfg, name="pid")
    conf = config_from_vector(res.x, base)
    conf["provenance"] = res.provenance
    return {"config": conf, **tuning_record(res), "bounds": {n: list(bounds[n]) for n in GAIN_NAMES}}


def _tune_hnfn(cfg: ComparisonConfig, pid_config: Mapping[str, Any]) -> dict[str, Any]:
    """Stage 1 on the comparison PID's run on the tuning path, stage 2 with the common tuner."""
    from hnfn_auv.control.generation import GenerationConfig, stage2_closed_loop, structure_summary
    from hnfn_auv.control.hnfn_controller import HNFNAutopilot
    from hnfn_auv.control.pid import pid_from_config
    from hnfn_auv.sim.experiments import stage1_from_run
    from hnfn_auv.sim.runner import run_closed_loop

    sc = tuning_scenario(cfg)
    ctx, veh = _context(sc)
    pid = pid_from_config({k: v for k, v in pid_config.items() if k != "provenance"}, ctx, "<comparison pid>")
    run = run_closed_loop(sc, pid, progress=False, vehicle=veh, metrics=False)
    if run.diverged:
        raise RuntimeError(f"comparison: the tuned PID's run on {sc.name} stopped: {run.message}")
    w = pid.wiring
    gcfg = GenerationConfig()
    loops1 = stage1_from_run(run.columns, w, ctx.output_min, ctx.output_max, gcfg)

    def make(loops):
        return HNFNAutopilot(loops, output_names=ctx.output_names, wiring=w, name="hnfn_fixed")

    loops2, info = stage2_closed_loop(loops1, make, comparison_objective(cfg), cfg.budget(), "gains", gcfg.de,
                                      description=comparison_cost_description(cfg))
    info["provenance"].update(tuning_scenario=cfg.tuning_scenario, controller="hnfn_fixed (stage 2)",
                              robust_tuning=cfg.robust_tuning)
    return {"loops": [lp.to_dict() for lp in loops2], "stage2": info,
            "structures": {lp.name: structure_summary(lp) for lp in loops2}}


def _model_based(kind: str):
    """(settings class, bounds, builder) of a model-based controller type, or None if not installed."""
    try:
        if kind == "hnfn_2dof":
            from hnfn_auv.control.model_based import TWO_DOF_BOUNDS, TwoDOFSettings, build_hnfn_2dof

            return TwoDOFSettings, TWO_DOF_BOUNDS, build_hnfn_2dof
        from hnfn_auv.control.mpc import MPC_BOUNDS, MPCSettings, build_hnfn_mpc

        return MPCSettings, MPC_BOUNDS, build_hnfn_mpc
    except ImportError:
        return None


class ModelBasedBuilder:
    """``build(v)``: the model-based controller ``kind`` with the tunable vector ``v`` over the model in
    ``identifier_path`` (loaded once per process); picklable, so a generation can run on an executor."""

    def __init__(self, kind: str, identifier_path: str, context, base_settings: Mapping[str, Any]):
        self.kind, self.identifier_path, self.context = kind, str(identifier_path), context
        self.base_settings = dict(base_settings)

    def __call__(self, v: np.ndarray):
        settings_cls, _, build = _model_based(self.kind)
        base = settings_cls.model_validate(self.base_settings)
        return build(_identifier(self.identifier_path), self.context, base.with_vector(v), name=self.kind)


def _tune_model_based(cfg: ComparisonConfig, kind: str, identifier_path: str, map_fn: Callable = map) -> dict[str, Any]:
    mb = _model_based(kind)
    if mb is None:
        raise RuntimeError(f"{kind}: controller type not available in this installation")
    settings_cls, bounds, _ = mb
    sc = tuning_scenario(cfg)
    ctx, _ = _context(sc)
    start = tuning_start(kind, cfg)
    base = settings_cls() if start is None else settings_cls.model_validate(start)
    res = tune_for_comparison(ModelBasedBuilder(kind, identifier_path, ctx, base.model_dump(mode="python")),
                              base.tunable_vector(), bounds[:, 0], bounds[:, 1], cfg, name=kind, map_fn=map_fn)
    return {"settings": base.with_vector(res.x).model_dump(mode="json"), **tuning_record(res),
            "provenance": res.provenance}


def _tune_on_executor(tasks: Sequence[Mapping[str, Any]], executor) -> list[tuple[int, Any]]:
    """Every tuning at once, sharing the executor's workers: each model-based controller's search runs in a
    thread of this process and sends each generation's candidates to the executor (``map_ordered``), the
    PID and the HNFN (cheap) run as one task. [choice: with the robust objective every evaluation flies two
    plants, and the MPC's 241 evaluations in one worker would be the whole stage's critical path (about
    500 s idle, docs/control.md); spread over the workers the tuning costs its total CPU time / workers.
    Every search is deterministic whatever the order its candidates finish in.]"""
    from concurrent.futures import ThreadPoolExecutor

    def one(i: int) -> tuple[int, Any]:
        t = tasks[i]
        try:
            if t["kind"] == "pid+hnfn":
                (_, r), = executor.map(tune_task, [t])  # one task on one worker (a TaskError if it failed)
                return i, r
            cfg = ComparisonConfig(**t["cfg"])
            return i, {t["kind"]: _tune_model_based(cfg, t["kind"], t["identifier"], map_fn=executor.map_ordered)}
        except Exception as exc:  # noqa: BLE001 - reported like the executor's TaskError
            return i, f"comparison: tuning: {type(exc).__name__}: {exc}"

    with ThreadPoolExecutor(max_workers=len(tasks)) as pool:
        return list(pool.map(one, range(len(tasks))))


def tune_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """One tuning job of :func:`prepare_controllers` (top level: runs in a worker process)."""
    cfg = ComparisonConfig(**task["cfg"])
    if task["kind"] == "pid+hnfn":
        pid = _tune_pid(cfg, task["pid_base"])
        return {"pid": pid, "hnfn": _tune_hnfn(cfg, pid["config"])}
    return {task["kind"]: _tune_model_based(cfg, task["kind"], task["identifier"])}


def prepare_controllers(spec_dir: Path, identifier_path: Path, pid_base: Mapping[str, Any], cfg: ComparisonConfig,
                        executor=None) -> dict[str, Any]:
    """Tune every compared controller (in parallel on ``executor``); write ``spec_dir/controllers.json``.

    Returns the spec: per controller what :func:`fly_task` needs to rebuild it, plus ``missing``
    (controller -> why it is left out).
    """
    from hnfn_auv.io import write_json

    b = cfg.budget()
    spec: dict[str, Any] = {"identifier": str(identifier_path), "budget": {
        "method": b.describe(), "search": b.method, "pop_size": b.pop_size, "generations": b.generations,
        "sigma0": b.sigma0 if b.method == "cma-es" else None, "seed": b.seed, "evaluations": b.evaluations},
        "missing": {}}
    tasks = [{"kind": "pid+hnfn", "cfg": cfg.model_dump(mode="json"), "pid_base": dict(pid_base)}]
    for kind in ("hnfn_mpc", "hnfn_2dof"):  # the slowest first
        if kind not in cfg.controllers:
            continue
        if _model_based(kind) is None:
            spec["missing"][kind] = ("not available: the model-based controller types (control/model_based.py, "
                                     "control/mpc.py) are not in this installation")
            continue
        tasks.append({"kind": kind, "cfg": cfg.model_dump(mode="json"), "identifier": str(identifier_path)})
    results = _map(tune_task, tasks, "comparison: tuning", executor) if executor is None else \
        _tune_on_executor(tasks, executor)
    for i, r in results:
        if isinstance(r, dict):
            spec.update(r)
        else:
            kind = tasks[i]["kind"]
            if kind == "pid+hnfn":
                raise RuntimeError(f"comparison: tuning the PID and the HNFN failed: {r}")
            spec["missing"][kind] = f"tuning failed: {r}"
    write_json(Path(spec_dir) / "controllers.json", spec)
    return spec


# --------------------------------------------------------------------------- runs

_CACHE: dict[str, Any] = {}


def _spec(spec_dir: str) -> dict[str, Any]:
    if spec_dir not in _CACHE:
        from hnfn_auv.io import read_json

        _CACHE[spec_dir] = read_json(Path(spec_dir) / "controllers.json")
    return _CACHE[spec_dir]


def _identifier(path: str):
    key = "ident:" + path
    if key not in _CACHE:
        from hnfn_auv.ident.identifier import CoupledIdentifier

        _CACHE[key] = CoupledIdentifier.load(path)
    return _CACHE[key]


def build_compared(kind: str, spec: Mapping[str, Any], sc: Scenario, adaptation: Mapping[str, Any] | None = None):
    """The compared controller ``kind`` from the spec written by :func:`prepare_controllers`."""
    from hnfn_auv.control.adaptation import AdaptationConfig, LoopParams
    from hnfn_auv.control.hnfn_controller import HNFNAutopilot
    from hnfn_auv.control.pid import pid_from_config

    ctx, _ = _context(sc)
    if kind == "pid":
        c = pid_from_config({k: v for k, v in spec["pid"]["config"].items() if k != "provenance"}, ctx, "<comparison pid>")
        c.name = "pid"
        return c
    if kind in ("hnfn_fixed", "hnfn_adaptive"):
        loops = [LoopParams.from_dict(d, f"comparison hnfn loops[{i}]") for i, d in enumerate(spec["hnfn"]["loops"])]
        w = ctx.wiring()
        if kind == "hnfn_fixed":
            return HNFNAutopilot(loops, AdaptationConfig(enabled=False), None, ctx.output_names, kind, w)
        from hnfn_auv.control.model_based import MODEL_STEP_LIMIT

        ident = _identifier(spec["identifier"]).online()
        # the identifier's on-line step bounded as for the model-based controllers: at the paper's
        # bound the backbone model's residual learns its whole one-step error each sample, and under
        # 5 % sensor noise the sensitivity the paper's law reads wanders (pitch 10.7 deg, docs/control.md)
        conf = {"identifier_step_limit": MODEL_STEP_LIMIT, **dict(adaptation or {})}
        return HNFNAutopilot(loops, AdaptationConfig(enabled=True, **conf), ident, ctx.output_names, kind, w)
    mb = _model_based(kind)
    if mb is None or kind not in spec:
        raise RuntimeError(f"{kind}: not prepared ({spec.get('missing', {}).get(kind, 'unknown controller')})")
    settings_cls, _, build = mb
    ctl = build(_identifier(spec["identifier"]), ctx, settings_cls.model_validate(spec[kind]["settings"]), name=kind)
    from hnfn_auv.control.supervisor import supervise  # the fallback: the compared PID (docs/control.md)

    return supervise(ctl, ctx, build_compared("pid", spec, sc) if ctl.settings.supervisor.enabled else None)


SERIES = ("t", "pitch_error", "yaw_error", "psi_ref", "theta_ref", "turning")


def fly_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Fly one (condition, seed, controller) of the sweep; returns its metrics (plain data).

    Top level and built from plain data, so it runs the same in this process or in a worker.
    """
    from hnfn_auv.sim.runner import run_closed_loop

    cfg = ComparisonConfig(**task["cfg"])
    sc = condition_scenario(task["condition"], task["seed"], cfg)
    ctrl = build_compared(task["controller"], _spec(task["spec_dir"]), sc, task.get("adaptation"))
    res = run_closed_loop(sc, ctrl, progress=False)
    m = res.metrics
    out = {k: m.get(k) for k in COMPARISON_METRICS if k != "saturation_fraction"}
    out["saturation_fraction"] = m.get("saturation_fraction_mean")
    out["saturation_by_input"] = m.get("saturation_fraction")
    out.update({k: m.get(k) for k in EXTRA_METRICS})
    out.update(condition=task["condition"], seed=int(task["seed"]), scenario_seed=int(sc.seed),
               controller=task["controller"], completed=bool(not res.diverged), message=res.message)
    if hasattr(ctrl, "hand_overs"):  # supervised (control/supervisor.py): its hand-overs to the PID and back
        out.update(hand_overs=int(ctrl.hand_overs), hand_backs=int(ctrl.hand_backs))
    if task.get("stats") and hasattr(ctrl, "stats"):  # the controller's own counters (benchmarks)
        out["stats"] = ctrl.stats()
    if task.get("keep_series"):
        out["series"] = {k: np.asarray(res.columns[k], dtype=float).tolist() for k in SERIES if k in res.columns}
    return out


def sweep_tasks(spec: Mapping[str, Any], spec_dir: Path, cfg: ComparisonConfig,
                adaptation: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every (condition, seed, controller) run of the sweep, the slowest controllers first."""
    order = [k for k in ("hnfn_mpc", "hnfn_2dof", "hnfn_adaptive", "hnfn_fixed", "pid") if k in cfg.controllers]
    order = [k for k in order if k not in spec.get("missing", {})]
    tasks = []
    for kind in order:
        for cond in cfg.conditions:
            for s in range(cfg.seeds):
                tasks.append({"condition": cond, "seed": s, "controller": kind, "spec_dir": str(spec_dir),
                              "cfg": cfg.model_dump(mode="json"), "adaptation": dict(adaptation or {}),
                              "keep_series": cond == cfg.keep_series and s == 0})
    return tasks


def _map(fn, tasks: Sequence[Any], description: str, executor=None):
    """(index, result or TaskError) of every task, on ``executor`` or serially in this process.

    Yields as tasks finish (so the caller can save each at once); the caller's own progress bar
    shows the progress (``description`` names the work in errors only).
    """
    if executor is not None:
        yield from executor.map(fn, tasks)
        return
    for i, t in enumerate(tasks):
        try:
            r = fn(t)
        except Exception as exc:  # noqa: BLE001 - reported like the executor's TaskError
            r = f"{description}: {type(exc).__name__}: {exc}"
        yield i, r


# --------------------------------------------------------------------------- statistics


def _t95(n: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, n - 1)) if n > 1 else math.nan


def mean_ci(values: Iterable[float | None]) -> dict[str, Any]:
    """Mean and 95 % confidence interval (Student t) of the finite values; ``n`` how many."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    m = float(np.mean(v))
    if v.size < 2:
        return {"mean": m, "ci95": [None, None], "n": 1}
    h = _t95(v.size) * float(np.std(v, ddof=1)) / math.sqrt(v.size)
    return {"mean": m, "ci95": [m - h, m + h], "n": int(v.size)}


def ratio_ci(reference: Sequence[float | None], other: Sequence[float | None]) -> dict[str, Any]:
    """Paired ratio reference / other per seed: geometric mean and its 95 % interval (t on the logs)."""
    logs = []
    for a, b in zip(reference, other):
        if a is None or b is None or not (a > 0 and b > 0) or not (math.isfinite(a) and math.isfinite(b)):
            continue
        logs.append(math.log(a / b))
    if not logs:
        return {"mean": None, "ci95": [None, None], "n": 0}
    lm = float(np.mean(logs))
    if len(logs) < 2:
        return {"mean": math.exp(lm), "ci95": [None, None], "n": 1}
    h = _t95(len(logs)) * float(np.std(logs, ddof=1)) / math.sqrt(len(logs))
    return {"mean": math.exp(lm), "ci95": [math.exp(lm - h), math.exp(lm + h)], "n": len(logs)}


def summarise(runs: Iterable[Mapping[str, Any]], cfg: ComparisonConfig) -> dict[str, Any]:
    """``{condition: {controller: {metric: {"mean", "ci95"}, ..., "ratio_to_pid": {metric: {...}}}}}``.

    A run that stopped early counts as missing for its metrics (``completed`` says how many flew).
    Ratios pair each seed's PID value with the controller's on the same seed.
    """
    by: dict[tuple[str, str], dict[int, Mapping[str, Any]]] = {}
    for r in runs:
        by.setdefault((r["condition"], r["controller"]), {})[int(r["seed"])] = r
    out: dict[str, Any] = {}
    for cond in cfg.conditions:
        pid = by.get((cond, "pid"), {})
        block: dict[str, Any] = {}
        for kind in cfg.controllers:
            runs_k = by.get((cond, kind))
            if not runs_k:
                continue
            seeds = sorted(runs_k)
            ok = {s: runs_k[s] for s in seeds if runs_k[s].get("completed")}
            entry: dict[str, Any] = {m: mean_ci([ok[s].get(m) for s in ok]) for m in COMPARISON_METRICS}
            entry["n_seeds"] = len(seeds)
            entry["completed"] = len(ok)
            if kind != "pid" and pid:
                common = [s for s in seeds if s in pid and pid[s].get("completed") and s in ok]
                entry["ratio_to_pid"] = {m: ratio_ci([pid[s].get(m) for s in common], [ok[s].get(m) for s in common])
                                         for m in COMPARISON_METRICS}
            block[kind] = entry
        out[cond] = block
    return out


def goal_check(summary: Mapping[str, Any], factor: float = 1.5) -> dict[str, Any]:
    """Whether hnfn_mpc or hnfn_2dof beats the PID by ``factor`` on pitch and yaw RMSE in every
    condition with the lower end of the ratio's CI above 1, every seed's run completed; per
    controller and condition."""
    out: dict[str, Any] = {"factor": factor, "controllers": {}}
    for kind in ("hnfn_mpc", "hnfn_2dof"):
        per = {}
        for cond, block in summary.items():
            r = block.get(kind, {}).get("ratio_to_pid")
            if not r:
                continue
            e = block[kind]
            # a run that stopped early is a failure of the controller, not a missing sample
            ok = e.get("completed") == e.get("n_seeds") and block.get("pid", {}).get("completed") == e.get("n_seeds")
            for m in ("pitch_rmse_deg", "yaw_rmse_deg"):
                mean, lo = r[m]["mean"], r[m]["ci95"][0]
                ok &= mean is not None and mean >= factor and lo is not None and lo > 1.0
            per[cond] = bool(ok)
        if per:
            out["controllers"][kind] = {"per_condition": per, "met": all(per.values()) and len(per) == len(summary)}
    out["met"] = any(v["met"] for v in out["controllers"].values())
    return out
