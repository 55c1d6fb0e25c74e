"""The closed-loop tracking cost used to tune controllers, and PID tuning on a scenario.

    J = mean((e_theta / 5 deg)^2) + mean((e_psi / 10 deg)^2)
        + mean((e_along / 5 m)^2) + mean((e_cross / 2 m)^2) + mean((e_depth / 1 m)^2)
        + 0.1 sum_i mean((u_i / u_max_i)^2) + 10 sum_i mean((du_i / u_max_i)^2)

over the whole run (true errors, applied commands; ``du`` the change per control step, which
penalises chattering). The scales are our choice: they weigh 5 deg of pitch error like 10 deg
of yaw error, 2 m of cross-track and 1 m of depth error. The angle scales are a parameter
(``angle_scales_deg``): the controller comparison on the planned reference, where the errors are
sub-degree in pitch, uses smaller ones (``hnfn_auv.sim.comparison.COMPARISON_ANGLE_SCALES_DEG``). A run that stops early costs
``1000 * (2 - fraction of the run flown)``, always worse than any completed run of sane gains.
The same cost and the same evaluation budget serve every controller that is tuned by
simulation, so comparisons are fair.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from .runner import RunResult, run_closed_loop
from .scenario import Scenario, load_scenario

__all__ = ["ANGLE_SCALES_DEG", "COST_DESCRIPTION", "MeanObjective", "cost_description", "closed_loop_cost", "scenario_objective", "tune_pid_for_scenario"]

COST_DESCRIPTION = (
    "J = mean((e_theta/5deg)^2) + mean((e_psi/10deg)^2) + mean((e_along/5m)^2) + mean((e_cross/2m)^2) "
    "+ mean((e_depth/1m)^2) + 0.1 sum mean((u/umax)^2) + 10 sum mean((du/umax)^2); stopped run: 1000 (2 - fraction flown)"
)


#: cost of a run that stopped early is STOPPED_COST (2 - fraction flown), above every completed run's
STOPPED_COST = 1000.0


#: the angle scales of J (pitch, yaw) in degrees: the default, for paths whose angle errors are
#: several degrees (the paper's square path with its LOS command jumps)
ANGLE_SCALES_DEG = (5.0, 10.0)


def cost_description(angle_scales_deg=ANGLE_SCALES_DEG) -> str:
    """The text of J with the given angle scales (recorded in every tuning's provenance)."""
    p, y = (f"{float(v):g}" for v in angle_scales_deg)
    return COST_DESCRIPTION.replace("5deg", f"{p}deg", 1).replace("10deg", f"{y}deg", 1)


def closed_loop_cost(result: RunResult, input_max=None, angle_scales_deg=ANGLE_SCALES_DEG) -> float:
    c = result.columns
    n = c["t"].shape[0]
    if result.diverged or n == 0:
        return STOPPED_COST * (2.0 - n / max(result.scenario.n_steps, 1))

    def ms(v, scale):
        v = np.asarray(v, dtype=float)
        v = v[np.isfinite(v)]
        return float(np.mean((v / scale) ** 2)) if v.size else 0.0

    j = ms(c["pitch_error"], math.radians(angle_scales_deg[0])) + ms(c["yaw_error"], math.radians(angle_scales_deg[1]))
    j += ms(c["along_track_error"], 5.0) + ms(c["cross_track_error"], 2.0) + ms(c["depth_error"], 1.0)
    names = [k[4:] for k in c if k.startswith("cmd_") and not k.startswith("cmd_raw_")]
    lim = result.extra.get("limits")
    for i, nm in enumerate(names):
        umax = 1.0
        if input_max is not None:
            umax = float(input_max[i])
        elif lim is not None:
            umax = max(abs(lim[0][i]), abs(lim[1][i]))
        u = c[f"cmd_{nm}"] / umax
        j += 0.1 * float(np.mean(u**2))
        if n > 1:
            j += 10.0 * float(np.mean(np.diff(u) ** 2))
    return j


def scenario_objective(scenario: Scenario | str, vehicle=None, angle_scales_deg=ANGLE_SCALES_DEG) -> Callable[[Any], float]:
    """``objective(controller) -> J`` flying the controller through the scenario (no progress bar),
    J with the angle scales ``angle_scales_deg`` (pitch, yaw)."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if vehicle is None:
        from hnfn_auv.vehicle import load_vehicle

        vehicle = load_vehicle(scenario.vehicle)

    return ScenarioObjective(scenario, vehicle, angle_scales_deg)


class ScenarioObjective:
    """``J`` of a controller flown through a scenario; picklable, so DE generations can run on an executor."""

    def __init__(self, scenario: Scenario, vehicle, angle_scales_deg=ANGLE_SCALES_DEG):
        self.scenario = scenario
        self.vehicle = vehicle
        self.angle_scales_deg = tuple(float(v) for v in angle_scales_deg)

    def __call__(self, controller) -> float:
        res = run_closed_loop(self.scenario, controller, progress=False, vehicle=self.vehicle, metrics=False)
        return closed_loop_cost(res, angle_scales_deg=getattr(self, "angle_scales_deg", ANGLE_SCALES_DEG))


class MeanObjective:
    """The mean of several objectives' costs for one controller (e.g. J on the nominal and on a perturbed
    plant: the comparison's robust tuning objective); picklable when its parts are.

    The parts fly the same controller one after the other; the runner resets it at the start of each
    run (a model-based controller back to its model as loaded), so no part inherits another's run
    state. ``last`` keeps the parts' costs of the latest call.
    """

    def __init__(self, parts):
        self.parts = tuple(parts)
        if not self.parts:
            raise ValueError("MeanObjective: no objectives")
        self.last: tuple[float, ...] = ()

    def __call__(self, controller) -> float:
        vals = []
        for part in self.parts:
            vals.append(float(part(controller)))
        self.last = tuple(vals)
        return float(np.mean(vals))


def tune_pid_for_scenario(
    scenario: Scenario | str = "pid-tuning",
    base: str = "pid-default",
    *,
    pop_size: int = 16,
    generations: int = 24,
    seed: int = 0,
    progress: bool = True,
    executor=None,
):
    """Tune the PID gains on ``scenario`` (default: the tuning path, not a test path).

    With an :class:`~hnfn_auv.sim.executor.Executor`, each DE generation runs on it (same result)."""
    from hnfn_auv.control.base import ControllerContext, read_controller_file
    from hnfn_auv.control.tuning import tune_pid
    from hnfn_auv.vehicle import load_vehicle

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    vehicle = load_vehicle(scenario.vehicle)
    ctx = ControllerContext.from_vehicle(vehicle, scenario.control_period)
    base_cfg, _ = read_controller_file(base)
    base_cfg = {k: v for k, v in base_cfg.items() if k != "provenance"}
    objective = scenario_objective(scenario, vehicle)
    bar = None
    cb = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn("tune PID on " + scenario.name), BarColumn(), TextColumn("gen {task.completed}/{task.total}  best J {task.fields[best]:.4f}"), TimeElapsedColumn())
        bar.start()
        task = bar.add_task("de", total=generations, best=float("nan"))

        def cb(g, best):
            bar.update(task, completed=g, best=best)

    try:
        res = tune_pid(objective, base_cfg, ctx, pop_size=pop_size, generations=generations, seed=seed, progress=cb, description=COST_DESCRIPTION,
                       map_fn=map if executor is None else executor.map_ordered)
    finally:
        if bar is not None:
            bar.stop()
    if not res.cost < STOPPED_COST:
        raise ValueError(f"tuning on {scenario.name}: no candidate flew the whole run (best cost {res.cost:.4g}); "
                         "the gains are not written as tuned")
    res.provenance["tuning_scenario"] = scenario.name
    res.config["provenance"]["tuning_scenario"] = scenario.name
    return res
