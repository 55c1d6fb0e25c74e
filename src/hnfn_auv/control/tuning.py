"""Automatic tuning of the PID autopilot with Differential Evolution on a fixed evaluation budget.

The tuner searches the nine gains (kp, ki, kd of surge, pitch and yaw) in log10 space inside
``BOUNDS`` with :func:`hnfn_auv.hnfn.de.differential_evolution` (DE/rand/1/bin). What a
candidate costs is given by the caller as ``objective(controller) -> float``: this module does
not know how a controller is flown, so it stays below the simulation layer (``hnfn_auv.sim.cost``
provides the closed-loop objective of a scenario). The budget (``pop_size * (generations + 1)``
closed-loop evaluations) is recorded in the result so the adaptive controller can be given the
same one.

The tuned gains are written as a controller file with their provenance (method, tuning
scenario, cost, budget, date) by :func:`write_pid_file`.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .base import ControllerContext
from .pid import PIDAutopilot, pid_from_config

__all__ = ["BOUNDS", "GAIN_NAMES", "TUNING_METHODS", "TunedController", "TuningBudget", "TuningResult", "config_from_vector", "tune_controller", "tune_pid",
           "vector_from_config", "write_pid_file"]

LOOPS = ("surge", "pitch", "yaw")
GAIN_NAMES = tuple(f"{loop}.{g}" for loop in LOOPS for g in ("kp", "ki", "kd"))

#: Search box (gain units: surge N/m, N/(m s), N s/m; pitch and yaw N m/rad, N m/(rad s), N m s/rad).
BOUNDS: dict[str, tuple[float, float]] = {
    "surge.kp": (0.05, 20.0),
    "surge.ki": (1e-4, 2.0),
    "surge.kd": (0.1, 50.0),
    "pitch.kp": (0.5, 100.0),
    "pitch.ki": (1e-3, 20.0),
    "pitch.kd": (0.1, 100.0),
    "yaw.kp": (0.5, 100.0),
    "yaw.ki": (1e-3, 20.0),
    "yaw.kd": (0.1, 100.0),
}


def vector_from_config(cfg: Mapping[str, Any], bounds: Mapping[str, tuple[float, float]] = BOUNDS) -> np.ndarray:
    """log10 of the nine gains of a PID controller config (missing ki/kd -> the lower bound of ``bounds``)."""
    v = []
    for name in GAIN_NAMES:
        loop, g = name.split(".")
        val = float(cfg[loop].get(g, 0.0))
        v.append(math.log10(max(val, bounds[name][0])))
    return np.array(v)


def config_from_vector(v: np.ndarray, base: Mapping[str, Any]) -> dict[str, Any]:
    """A PID config equal to ``base`` with the nine gains set to ``10 ** v``."""
    cfg = {k: (dict(val) if isinstance(val, Mapping) else val) for k, val in base.items()}
    for name, x in zip(GAIN_NAMES, np.asarray(v, dtype=float)):
        loop, g = name.split(".")
        cfg[loop][g] = float(10.0**x)
    return cfg


TUNING_METHODS = ("cma-es", "de")


@dataclass(frozen=True)
class TuningBudget:
    """The search every tuned controller gets: method, population, generations, seed.

    ``method``:

    - ``"cma-es"`` (the comparison's): CMA-ES (Hansen's ``cma`` package) in the search box
      normalised to the unit cube, started at ``x0`` with the step ``sigma0`` (a fraction of each
      coordinate's range), ``pop_size`` candidates a generation. ``evaluations = 1 + pop_size *
      generations`` closed-loop runs: ``x0`` and the generations.
    - ``"de"``: DE/rand/1/bin (:func:`hnfn_auv.hnfn.de.differential_evolution`, F, CR), the first
      population drawn around ``x0`` with ``init_spread`` and ``x0`` one of its members.
      ``evaluations = pop_size * (generations + 1)``.
    """

    pop_size: int = 16
    generations: int = 24
    F: float = 0.5
    CR: float = 0.9
    init_spread: float = 0.15
    seed: int = 0
    method: str = "de"
    sigma0: float = 0.2

    def __post_init__(self):
        if self.method not in TUNING_METHODS:
            raise ValueError(f"tuning: unknown method {self.method!r}; expected one of {', '.join(TUNING_METHODS)}")
        if self.pop_size < (2 if self.method == "cma-es" else 4) or self.generations < 0:
            raise ValueError(f"tuning: pop_size {self.pop_size} / generations {self.generations} too small for {self.method}")
        if not 0.0 < self.sigma0 <= 1.0:
            raise ValueError(f"tuning: sigma0 must be in (0, 1] (a fraction of the search box), got {self.sigma0}")

    @property
    def evaluations(self) -> int:
        if self.method == "cma-es":
            return 1 + self.pop_size * self.generations
        return self.pop_size * (self.generations + 1)

    def describe(self) -> str:
        if self.method == "cma-es":
            return (f"CMA-ES in the normalised search box from the starting point, step {self.sigma0:g} of the box, "
                    f"{self.pop_size} candidates x {self.generations} generations + the start = {self.evaluations} runs")
        return (f"Differential Evolution (DE/rand/1/bin, F {self.F:g}, CR {self.CR:g}) around the starting point, "
                f"population {self.pop_size} x {self.generations + 1} = {self.evaluations} runs")


@dataclass
class TunedController:
    """What :func:`tune_controller` found: the parameter vector, its cost, the spent budget.

    ``values`` is the cost of every closed-loop evaluation in the order they were run (the start
    first), ``history`` the best cost so far after each (``history[-1] == cost``); ``n_evals`` is
    how many evaluations were run, counted, not taken from the budget.
    """

    x: np.ndarray
    cost: float
    initial_cost: float
    n_evals: int
    budget: TuningBudget
    history: np.ndarray = field(repr=False)
    provenance: dict[str, Any] = field(default_factory=dict)
    values: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)


class _EvaluationLog:
    """Counts and keeps every cost that goes through ``map_fn`` (in the calling process, so the count
    holds when the evaluations run on an executor)."""

    def __init__(self, map_fn: Callable):
        self.map_fn = map_fn
        self.values: list[float] = []

    def map(self, fn: Callable, vectors) -> list[float]:
        vals = [float(v) for v in self.map_fn(fn, list(vectors))]
        self.values.extend(vals)
        return vals


def _cma_es(cost: Callable[[np.ndarray], float], x0: np.ndarray, f0: float, lo: np.ndarray, hi: np.ndarray,
            budget: TuningBudget, map_fn: Callable, progress: Callable[[int, float], None] | None):
    """CMA-ES over [lo, hi] normalised to the unit cube; the best of every evaluation (x0 included)."""
    import cma

    span = np.where(hi > lo, hi - lo, 1.0)
    z0 = (x0 - lo) / span
    rng = np.random.default_rng(budget.seed)
    opts = {"bounds": [0.0, 1.0], "popsize": budget.pop_size, "verbose": -9,
            # the package's own random stream is replaced by ours (seeded, no global numpy state)
            "seed": np.nan, "randn": lambda *shape: rng.standard_normal(shape),
            # the budget, not a convergence test, ends the search
            "tolfun": 0.0, "tolfunhist": 0.0, "tolx": 0.0, "tolflatfitness": 10**9, "tolstagnation": 10**9,
            "tolupsigma": 1e300, "maxiter": 10**9}
    es = cma.CMAEvolutionStrategy(z0.tolist(), budget.sigma0, opts)
    best_x, best_f = x0.copy(), f0
    if progress is not None:
        progress(0, best_f)
    for g in range(1, budget.generations + 1):
        zs = [np.clip(np.asarray(z, float), 0.0, 1.0) for z in es.ask()]
        xs = [lo + span * z for z in zs]
        vals = np.array(map_fn(cost, xs), dtype=float)
        vals[~np.isfinite(vals)] = np.inf
        i = int(np.argmin(vals))
        if vals[i] < best_f:
            best_x, best_f = xs[i].copy(), float(vals[i])
        # CMA-ES ranks the candidates; a run that produced no number is ranked last
        es.tell(zs, np.where(np.isfinite(vals), vals, 1e30).tolist())
        if progress is not None:
            progress(g, best_f)
    return best_x, best_f


def tune_controller(
    build: Callable[[np.ndarray], Any],
    objective: Callable[[Any], float],
    x0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    budget: TuningBudget,
    *,
    progress: Callable[[int, float], None] | None = None,
    description: str = "",
    method: str | None = None,
    map_fn: Callable = map,
) -> TunedController:
    """Minimise ``objective(build(x))`` over the box [lower, upper] with the given budget.

    The one tuner every controller of a comparison goes through: ``build`` turns a parameter vector
    into a controller, ``objective`` flies it (e.g. :func:`hnfn_auv.sim.cost.scenario_objective` on
    the tuning path with the nominal plant) and returns the cost. The search starts at ``x0``
    (clipped to the box), whose cost is recorded as ``initial_cost``; exactly
    ``budget.evaluations`` closed-loop runs are spent, ``x0``'s included (counted, and checked).
    The result is never worse than ``x0``. ``method`` is the text recorded as the method
    (default: the budget's description).

    ``map_fn(cost, vectors)`` evaluates one generation (e.g. ``Executor.map_ordered`` of
    :mod:`hnfn_auv.sim.executor` to use every core; ``build`` and ``objective`` must then be
    picklable).
    """
    from hnfn_auv.hnfn.de import differential_evolution

    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    x0 = np.clip(np.asarray(x0, float), lo, hi)

    cost = BuiltCost(build, objective)
    log = _EvaluationLog(map_fn)
    initial = log.map(cost, [x0])[0]
    if budget.method == "cma-es":
        x, fun = _cma_es(cost, x0, initial if math.isfinite(initial) else math.inf, lo, hi, budget, log.map, progress)
    else:
        res = differential_evolution(cost, x0, lo, hi, pop_size=budget.pop_size, generations=budget.generations,
                                     F=budget.F, CR=budget.CR, init_spread=budget.init_spread, seed=budget.seed,
                                     progress=progress, map_fn=log.map, f0=initial)
        x, fun = res.x, res.fun
    values = np.array(log.values, dtype=float)
    if values.size != budget.evaluations:  # pragma: no cover - a defect of the search, never a silent budget change
        raise RuntimeError(f"tuning: {values.size} evaluations spent, the budget is {budget.evaluations}")
    history = np.minimum.accumulate(np.where(np.isfinite(values), values, np.inf))
    prov = {
        "method": method or budget.describe(),
        "search": budget.method,
        "objective": description,
        "cost": float(fun),
        "initial_cost": initial,
        "evaluations": int(values.size),
        "pop_size": budget.pop_size,
        "generations": budget.generations,
        "seed": budget.seed,
        "date": _dt.date.today().isoformat(),
    }
    if budget.method == "cma-es":
        prov["sigma0"] = budget.sigma0
    else:
        prov.update(F=budget.F, CR=budget.CR, init_spread=budget.init_spread)
    return TunedController(np.asarray(x, float), float(fun), initial, int(values.size), budget, history, prov, values)


@dataclass
class TuningResult:
    config: dict[str, Any]
    cost: float
    initial_cost: float
    n_evals: int
    pop_size: int
    generations: int
    seed: int
    history: np.ndarray = field(repr=False)
    provenance: dict[str, Any] = field(default_factory=dict)


@dataclass
class BuiltCost:
    """``objective(build(v))``: the cost of a parameter vector; picklable when both are."""

    build: Callable[[np.ndarray], Any]
    objective: Callable[[Any], float]

    def __call__(self, v: np.ndarray) -> float:
        return float(self.objective(self.build(v)))


@dataclass(frozen=True)
class PIDBuilder:
    """The PID built from a log10 gain vector around ``base_config``; picklable."""

    base_config: dict[str, Any]
    context: ControllerContext

    def __call__(self, v: np.ndarray) -> PIDAutopilot:
        return pid_from_config(config_from_vector(v, self.base_config), self.context, "<tuning>")


def tune_pid(
    objective: Callable[[PIDAutopilot], float],
    base_config: Mapping[str, Any],
    context: ControllerContext,
    *,
    pop_size: int = 16,
    generations: int = 24,
    F: float = 0.5,
    CR: float = 0.9,
    init_spread: float = 0.15,
    seed: int = 0,
    progress: Callable[[int, float], None] | None = None,
    description: str = "",
    map_fn: Callable = map,
) -> TuningResult:
    """Minimise ``objective`` over the PID gains, starting around ``base_config`` (:func:`tune_controller`)."""
    lo = np.log10([BOUNDS[n][0] for n in GAIN_NAMES])
    hi = np.log10([BOUNDS[n][1] for n in GAIN_NAMES])
    budget = TuningBudget(pop_size, generations, F, CR, init_spread, seed, method="de")
    res = tune_controller(PIDBuilder(dict(base_config), context), objective,
                          vector_from_config(base_config), lo, hi, budget, progress=progress, description=description,
                          map_fn=map_fn,
                          method="Differential Evolution (DE/rand/1/bin) on the nine gains in log10 space")
    cfg = config_from_vector(res.x, base_config)
    cfg["provenance"] = res.provenance
    return TuningResult(cfg, res.cost, res.initial_cost, res.n_evals, pop_size, generations, seed, res.history,
                        res.provenance)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_pid_file(path: str | Path, config: Mapping[str, Any], header: str = "") -> Path:
    """Write a PID controller config (with its ``[provenance]``) as TOML, atomically."""
    from hnfn_auv.io import atomic_write_text

    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()] if header else []
    for k, v in config.items():
        if not isinstance(v, Mapping):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in config.items():
        if isinstance(v, Mapping):
            lines.append("")
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                if vv is not None:
                    lines.append(f"{kk} = {_toml_value(vv)}")
    text = "\n".join(lines) + "\n"
    # the file must read back as the same controller
    import tomllib

    pid_from_config(tomllib.loads(text), ControllerContext(), str(path))
    return atomic_write_text(path, text)
