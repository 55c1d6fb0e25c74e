"""Three-stage generation of the HNFN controllers (the paper's §2.1, Fig. 2).

Stage 1 (off-line, data): for each loop, entropy structure generation and back-propagation on
closed-loop data (e, Δe) → u recorded from a conventional controller on a *training* reference.
Inputs are scaled to about [-1, 1] by gains set from the data (99th percentile of |e| and
|Δe|), the output by the actuator limit. The rule-creation threshold ENT̄ defaults to the paper's
values (surge 0.123, pitch 0.153, yaw 0.083).

Stage 2 (off-line, model-based): Differential Evolution refines the controllers on the
closed-loop tracking cost simulated with the *identified* model (the on-line identifier run in
free run, no adaptation, its predicted velocities integrated through the kinematics) over a set
of reference manoeuvres different from the test path. DE searches, per loop, the log factors of
the input gains g_e, g_de and of the output scale u_scale around the stage-1 solution (search
``gains``, 9 parameters [choice: a modest evaluation budget — the same the PID tuner gets —
suffices]) or, in addition, each rule's consequent factor, error-centre shift and width factor
(search ``network``), with the same number of evaluations.

Stage 3 (on-line) is the indirect adaptation of :mod:`hnfn_auv.control.adaptation`, run by the
:class:`~hnfn_auv.control.hnfn_controller.HNFNAutopilot`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hnfn_auv.control.adaptation import N_BASIS, LoopParams
from hnfn_auv.control.base import MEAS_INDEX
from hnfn_auv.hnfn.kernels import INIT_RANDOM, INIT_TARGET, bp_epochs, predict_batch, structure_batch

__all__ = [
    "LoopGenConfig",
    "DEBudget",
    "GenerationConfig",
    "ReferenceProfile",
    "training_references",
    "stage1_loop",
    "stage1",
    "model_closed_loop",
    "model_tracking_cost",
    "stage2",
    "STAGE2_SEARCHES",
    "stage2_dimension",
    "structure_summary",
    "loop_errors",
]

LOOP_NAMES = ("surge", "pitch", "yaw")
_ITH, _IPSI = MEAS_INDEX["theta"], MEAS_INDEX["psi"]
_I_NU = slice(MEAS_INDEX["u"], MEAS_INDEX["r"] + 1)


class LoopGenConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    entropy_threshold: float = Field(ge=0.0, le=0.5, description="ENT-bar of eq. 15-16")
    sigma_init: float = Field(0.3, gt=0.0, description="width of a new rule (normalised)")
    max_rules: int = Field(8, ge=1)
    epochs: int = Field(30, ge=0)
    eta_w: float = Field(0.05, ge=0.0)
    eta_c: float = Field(0.01, ge=0.0)
    eta_s: float = Field(0.01, ge=0.0)
    init: str = Field("target", pattern="^(random|target)$", description="new rule consequent: random in [-1,1] or the sample's target")
    input_percentile: float = Field(99.0, gt=50.0, le=100.0)
    symmetric: bool = Field(False, description="add the mirrored samples (-e, -de) -> -u [choice: the yaw and pitch "
                            "dynamics are odd-symmetric, a short training run may turn one way only]")


class DEBudget(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pop_size: int = Field(10, ge=4)
    generations: int = Field(12, ge=0)
    F: float = 0.5
    CR: float = 0.9
    init_spread: float = 0.15
    log_bound: float = Field(math.log(4.0), gt=0.0, description="|log factor| of the gains searched around stage 1")
    rule_log_bound: float = Field(math.log(2.0), gt=0.0, description="|log factor| of a rule's consequent and widths "
                                  "(stage-2 search 'network') [choice]")
    centre_shift: float = Field(0.5, gt=0.0, description="|shift| of a rule's error centre, normalised (search 'network') [choice]")

    @property
    def evaluations(self) -> int:
        return self.pop_size * (self.generations + 1)


class GenerationConfig(BaseModel):
    """Defaults aim at the paper's structures (Tables 6-8)."""

    model_config = ConfigDict(extra="forbid")

    surge: LoopGenConfig = LoopGenConfig(entropy_threshold=0.123, max_rules=4)
    pitch: LoopGenConfig = LoopGenConfig(entropy_threshold=0.153, max_rules=3, symmetric=True)
    yaw: LoopGenConfig = LoopGenConfig(entropy_threshold=0.083, max_rules=3, symmetric=True)
    de: DEBudget = DEBudget()
    cost_weights: tuple[float, float, float] = Field((0.2, 1.0, 1.0), description="surge (per m), pitch and yaw (per deg)")
    effort_weight: float = Field(0.05, ge=0.0)
    seed: int = 0


# --------------------------------------------------------------------------- references


@dataclass
class ReferenceProfile:
    """Sampled references for the three loops: desired along-track position s_d (m), θ_d, ψ_d (rad)."""

    name: str
    dt: float
    s_d: np.ndarray
    theta_d: np.ndarray
    psi_d: np.ndarray
    speed: float

    @property
    def n(self) -> int:
        return int(self.s_d.shape[0])


def training_references(dt: float, duration: float = 120.0, n: int = 3, seed: int = 7, speed: float = 0.8) -> list[ReferenceProfile]:
    """Seeded step manoeuvres (heading steps of 20-120°, pitch steps within ±15°, constant speed).

    These are the stage-2 references: deliberately not the test path (a square wave with a
    straight descent).
    """
    rng = np.random.default_rng(seed)
    k = int(round(duration / dt))
    t = np.arange(k) * dt
    out = []
    for i in range(n):
        hold = rng.uniform(15.0, 30.0, size=64)
        switch = np.cumsum(hold)
        heading = np.cumsum(rng.choice([-1, 1], 64) * np.radians(rng.uniform(20, 120, 64)))
        pitch = np.radians(rng.uniform(-15, 15, 64))
        idx = np.searchsorted(switch, t)
        psi = np.where(t < switch[0], 0.0, heading[np.maximum(idx - 1, 0)])
        th = np.where(t < switch[0], 0.0, pitch[np.maximum(idx - 1, 0)])
        out.append(ReferenceProfile(f"steps-{i}", dt, speed * t, th, psi, speed))
    return out


# --------------------------------------------------------------------------- stage 1


def loop_errors(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e(k), Δe(k) = e(k) − e(k−1)), Δe(0) = 0, as the controller sees them."""
    e = np.asarray(e, dtype=float)
    de = np.zeros_like(e)
    de[1:] = np.diff(e)
    return e, de


@dataclass
class Stage1Info:
    n_rules: int
    created_ent: np.ndarray
    mse: np.ndarray
    guard_count: int
    fit_rmse: float
    n_samples: int


def stage1_loop(name: str, e: np.ndarray, u: np.ndarray, output_min: float, output_max: float,
                cfg: LoopGenConfig, seed: int = 0) -> tuple[LoopParams, Stage1Info]:
    """Entropy structure + BP on one loop's closed-loop data (e, Δe) → u."""
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    if e.shape != u.shape or e.ndim != 1 or e.size < 10:
        raise ValueError(f"stage 1 ({name}): expected two equal 1-D series of at least 10 samples, got {e.shape} and {u.shape}")
    ok = np.isfinite(e) & np.isfinite(u)
    e_, de_ = loop_errors(e)
    ok &= np.isfinite(de_)
    e_, de_, u_ = e_[ok], de_[ok], u[ok]
    pe = np.percentile(np.abs(e_), cfg.input_percentile)
    pde = np.percentile(np.abs(de_), cfg.input_percentile)
    if not (pe > 0 and pde > 0):
        raise ValueError(f"stage 1 ({name}): the recorded error does not vary (no excitation in the training run)")
    g_e, g_de = 1.0 / pe, 1.0 / pde
    scale = max(abs(output_min), abs(output_max))
    X = np.ascontiguousarray(np.clip(np.column_stack([g_e * e_, g_de * de_]), -1.0, 1.0))
    y = np.ascontiguousarray(np.clip(u_, output_min, output_max) / scale)
    if cfg.symmetric:
        X = np.ascontiguousarray(np.vstack([X, -X]))
        y = np.ascontiguousarray(np.concatenate([y, -y]))
    R = cfg.max_rules
    c = np.zeros((R, 2))
    s = np.ones((R, 2))
    W = np.zeros((N_BASIS, R))
    created_idx = np.full(R, -1, dtype=np.int64)
    created_ent = np.full(R, np.nan)
    init = INIT_TARGET if cfg.init == "target" else INIT_RANDOM
    n_rules = structure_batch(X, y, c, s, W, 0, R, cfg.entropy_threshold, cfg.sigma_init, 1e-6, np.pi, init, seed,
                              created_idx, created_ent)
    c, s, W = np.ascontiguousarray(c[:n_rules]), np.ascontiguousarray(s[:n_rules]), np.ascontiguousarray(W[:, :n_rules])
    mse = np.zeros(cfg.epochs)
    guard = 0
    if cfg.epochs:
        guard = bp_epochs(X, y, c, s, W, n_rules, 1e-6, np.pi, cfg.eta_w, cfg.eta_c, cfg.eta_s, cfg.epochs, True, 0.9,
                          True, seed, mse)
    pred = np.empty(X.shape[0])
    predict_batch(X, c, s, W, 1e-6, np.pi, pred)
    rmse = float(np.sqrt(np.mean((pred - y) ** 2)) * scale)
    lp = LoopParams(name, c, np.abs(s), W, g_e, g_de, scale, output_min, output_max,
                    meta={"entropy_threshold": cfg.entropy_threshold, "stage": 1})
    return lp, Stage1Info(n_rules, created_ent[:n_rules], mse, int(guard), rmse, int(X.shape[0]))


def stage1(data: Mapping[str, tuple[np.ndarray, np.ndarray]], limits: Mapping[str, tuple[float, float]],
           cfg: GenerationConfig) -> tuple[list[LoopParams], dict[str, Stage1Info]]:
    loops, info = [], {}
    for i, name in enumerate(LOOP_NAMES):
        if name not in data:
            raise ValueError(f"stage 1: no training data for loop {name!r}")
        e, u = data[name]
        lo, hi = limits[name]
        lp, inf = stage1_loop(name, e, u, lo, hi, getattr(cfg, name), seed=cfg.seed + i)
        loops.append(lp)
        info[name] = inf
    return loops, info


# --------------------------------------------------------------------------- stage 2


def _index(names: Sequence[str], wanted: str, what: str) -> int:
    try:
        return list(names).index(wanted)
    except ValueError:
        raise ValueError(f"identifier: {what} {wanted!r} not among {tuple(names)}") from None


def model_closed_loop(identifier_factory: Callable[[], Any], controller: Any, ref: ReferenceProfile,
                      max_pitch: float = math.radians(80.0)) -> dict[str, np.ndarray] | None:
    """Closed loop of a Controller on the identified model (free run, no adaptation).

    The model's predicted velocities are integrated through the kinematics (θ̇ = q, ψ̇ = r / cos θ,
    along-track progress u cos θ; roll neglected). Returns errors (n, 3) and commands (n, 3), or
    None if the model run diverged (non-finite prediction or |θ| > max_pitch).
    """
    from hnfn_auv.control.base import Measurement, Reference

    oid = identifier_factory()
    outs = tuple(oid.output_names)
    iu, iq, ir = (_index(outs, n, "output") for n in ("u", "q", "r"))
    ny = len(outs)
    nu = np.zeros(ny)
    nu[iu] = ref.speed
    oid.reset(nu)
    controller.reset()
    nan_y = np.full(ny, np.nan)
    n = ref.n
    dt = ref.dt
    E = np.empty((n, 3))
    U = np.empty((n, 3))
    th = ps = s = 0.0
    y = np.zeros(12)
    fresh = np.ones(12, dtype=bool)
    for k in range(n):
        t = k * dt
        e_s = ref.s_d[k] - s
        E[k, 0] = e_s
        E[k, 1] = _wrap(ref.theta_d[k] - th)
        E[k, 2] = _wrap(ref.psi_d[k] - ps)
        y[_ITH], y[_IPSI] = th, ps
        y[_I_NU] = nu
        u = controller.step(Measurement(t, y, fresh), Reference(t, float(ref.psi_d[k]), float(ref.theta_d[k]), e_s, ref.speed), dt)
        U[k] = u
        nu = oid.step(u, nan_y, adapt=False)
        if not np.all(np.isfinite(nu)):
            return None
        ct = math.cos(th)
        th += dt * nu[iq]
        ps += dt * nu[ir] / (ct if abs(ct) > 1e-3 else 1e-3)
        s += dt * nu[iu] * ct
        if abs(th) > max_pitch:
            return None
    return {"errors": E, "commands": U}


def _wrap(a: float) -> float:
    return a + 2.0 * math.pi * math.floor((math.pi - a) / (2.0 * math.pi))


def tracking_cost(E: np.ndarray, U: np.ndarray, limits: np.ndarray, weights: Sequence[float], effort_weight: float) -> float:
    """Σ_l w_l RMSE_l (surge in m, angles in deg) + effort_weight · mean Σ (u_l / u_max,l)²."""
    rm = np.sqrt(np.mean(E ** 2, axis=0))
    rm[1:] = np.degrees(rm[1:])
    umax = np.max(np.abs(limits), axis=1)
    eff = float(np.mean(np.sum((U / umax) ** 2, axis=1)))
    return float(np.dot(weights, rm) + effort_weight * eff)


def model_tracking_cost(identifier_factory, controller_factory: Callable[[], Any],
                        refs: Sequence[ReferenceProfile], limits: np.ndarray, weights: Sequence[float],
                        effort_weight: float, penalty: float = 1e6) -> float:
    """Mean tracking cost of a controller over the references, simulated on the identified model."""
    total = 0.0
    for ref in refs:
        res = model_closed_loop(identifier_factory, controller_factory(), ref)
        if res is None:
            return penalty
        total += tracking_cost(res["errors"], res["commands"], limits, weights, effort_weight)
    return total / len(refs)


STAGE2_SEARCHES = ("gains", "network")


def stage2_dimension(loops: Sequence[LoopParams], search: str) -> int:
    """Number of DE parameters of stage 2: 3 log gains per loop, plus 3 per rule for ``network``."""
    if search not in STAGE2_SEARCHES:
        raise ValueError(f"stage 2 search: expected one of {STAGE2_SEARCHES}, got {search!r}")
    d = 3 * len(loops)
    if search == "network":
        d += 3 * sum(lp.n_rules for lp in loops)
    return d


def stage2_bounds(loops: Sequence[LoopParams], search: str, de: "DEBudget") -> tuple[np.ndarray, np.ndarray]:
    """Box of the stage-2 search around stage 1 (z = 0 is the stage-1 controller)."""
    d = stage2_dimension(loops, search)
    hi = np.full(d, de.log_bound)
    if search == "network":
        o = 3 * len(loops)
        for lp in loops:
            for _ in range(lp.n_rules):
                hi[o:o + 3] = (de.rule_log_bound, de.centre_shift, de.rule_log_bound)
                o += 3
    return -hi, hi


def _scaled(loops: Sequence[LoopParams], z: np.ndarray, search: str = "gains") -> list[LoopParams]:
    """The loops at stage-2 parameters z.

    z[3l:3l+3] are the log factors of g_e, g_de and u_scale of loop l. With ``network`` every rule
    j of every loop adds three more, in loop order: the log factor of its consequent weights
    W[:, j] (its contribution), the shift of its centre along the error input (normalised units;
    the centre stays within ±1.5, the adaptation's bound) and the log factor of both its widths.
    """
    out = []
    o = 3 * len(loops)
    for i, lp in enumerate(loops):
        q = lp.copy()
        q.error_gain = lp.error_gain * math.exp(z[3 * i])
        q.delta_gain = lp.delta_gain * math.exp(z[3 * i + 1])
        q.output_scale = lp.output_scale * math.exp(z[3 * i + 2])
        if search == "network":
            for j in range(lp.n_rules):
                q.weights[:, j] = lp.weights[:, j] * math.exp(z[o])
                q.centres[j, 0] = min(max(lp.centres[j, 0] + z[o + 1], -1.5), 1.5)
                q.sigmas[j, :] = np.clip(np.abs(lp.sigmas[j, :]) * math.exp(z[o + 2]), 0.02, 3.0)
                o += 3
        q.meta = dict(lp.meta, stage=2, stage2_search=search)
        out.append(q)
    return out


def hnfn_factory(loops: Sequence[LoopParams]) -> Callable[[], Any]:
    """A factory of fixed (non-adaptive) HNFN autopilots with these loops."""

    def make():
        from hnfn_auv.control.hnfn_controller import HNFNAutopilot

        return HNFNAutopilot(loops)

    return make


@dataclass
class Stage2Cost:
    """The stage-2 objective of a parameter vector z; picklable when the identifier factory is."""

    loops: list
    identifier_factory: Any
    refs: list
    limits: np.ndarray
    weights: tuple
    effort_weight: float
    search: str

    def __call__(self, z) -> float:
        return model_tracking_cost(self.identifier_factory, hnfn_factory(_scaled(self.loops, z, self.search)), self.refs,
                                   self.limits, self.weights, self.effort_weight)


def stage2(loops: Sequence[LoopParams], identifier_factory, refs: Sequence[ReferenceProfile], cfg: GenerationConfig,
           progress: Callable[[int, float], None] | None = None, search: str = "gains",
           map_fn: Callable = map) -> tuple[list[LoopParams], dict[str, Any]]:
    """DE on the model-based closed-loop tracking cost; returns the refined loops and a summary.

    ``search``: ``gains`` (the 3 scaling factors of each loop) or ``network`` (those plus, per
    rule, the consequent factor, the error-centre shift and the width factor); the number of
    evaluations is ``cfg.de.evaluations`` either way. ``map_fn`` evaluates a DE generation (e.g.
    ``Executor.map_ordered``; the identifier factory must then be picklable).
    """
    from hnfn_auv.hnfn.de import differential_evolution

    limits = np.array([[lp.output_min, lp.output_max] for lp in loops])
    first: list[float] = []

    objective = Stage2Cost(list(loops), identifier_factory, list(refs), limits, tuple(cfg.cost_weights), cfg.effort_weight, search)

    def evaluate(fn, zs):
        vals = list(map_fn(fn, zs))
        if not first and vals:
            first.append(vals[0])  # DE evaluates its first member, the stage-1 controller (z = 0), first
        return vals

    lo, hi = stage2_bounds(loops, search, cfg.de)
    res = differential_evolution(objective, np.zeros(lo.size), lo, hi, pop_size=cfg.de.pop_size,
                                 generations=cfg.de.generations, F=cfg.de.F, CR=cfg.de.CR, init_spread=cfg.de.init_spread,
                                 seed=cfg.seed, progress=progress, map_fn=evaluate)
    new = _scaled(loops, res.x, search)
    info = {"search": search, "dimension": int(lo.size),
            "cost_stage1": float(first[0]) if first else float("nan"), "cost_stage2": float(res.fun),
            "evaluations": int(res.n_evals), "log_factors": res.x[:3 * len(loops)].tolist(), "z": res.x.tolist(),
            "history": np.asarray(res.history).tolist()}
    return new, info


def stage2_closed_loop(loops: Sequence[LoopParams], make: Callable[[list[LoopParams]], Any],
                       objective: Callable[[Any], float], budget, search: str = "gains", de: "DEBudget | None" = None,
                       progress: Callable[[int, float], None] | None = None, description: str = "") -> tuple[list[LoopParams], dict[str, Any]]:
    """Stage 2 through the comparison's common tuner (:func:`hnfn_auv.control.tuning.tune_controller`).

    The same search space as :func:`stage2` (``search``: ``gains`` or ``network``, bounds from
    ``de``), but the cost is ``objective(controller)``, the one every tuned controller of the
    comparison gets (closed loop on the tuning path, nominal plant), with the same ``budget``
    (a :class:`~hnfn_auv.control.tuning.TuningBudget`). ``make(loops)`` builds the fixed autopilot.
    """
    from hnfn_auv.control.tuning import tune_controller

    de = de or DEBudget()
    lo, hi = stage2_bounds(loops, search, de)
    res = tune_controller(lambda z: make(_scaled(loops, z, search)), objective, np.zeros(lo.size), lo, hi, budget,
                          progress=progress, description=description,
                          method=f"{budget.describe()}, on the stage-2 '{search}' factors")
    new = _scaled(loops, res.x, search)
    info = {"search": search, "dimension": int(lo.size), "cost_stage1": res.initial_cost, "cost_stage2": res.cost,
            "evaluations": res.n_evals, "log_factors": res.x[:3 * len(loops)].tolist(), "z": res.x.tolist(),
            "objective": description, "provenance": res.provenance,
            "history": [float(v) if math.isfinite(v) else None for v in np.asarray(res.values, dtype=float)]}
    return new, info


# --------------------------------------------------------------------------- report


def structure_summary(lp: LoopParams) -> dict[str, Any]:
    """Centres and widths in the loop's error units (m for surge, deg for pitch and yaw), like Tables 6-8."""
    ang = lp.name in ("pitch", "yaw")
    f = math.degrees(1.0) if ang else 1.0
    ce = lp.centres[:, 0] / lp.error_gain * f
    cde = lp.centres[:, 1] / lp.delta_gain * f
    we = np.abs(lp.sigmas[:, 0]) / lp.error_gain * f
    wde = np.abs(lp.sigmas[:, 1]) / lp.delta_gain * f
    order = np.argsort(ce)
    unit = "deg" if ang else "m"
    return {
        "n_rules": lp.n_rules,
        "entropy_threshold": lp.meta.get("entropy_threshold"),
        "centres_e": ce[order].tolist(),
        "widths_e": we[order].tolist(),
        "centres_de": cde[order].tolist(),
        "widths_de": wde[order].tolist(),
        "weights": lp.weights[:, order].tolist(),
        "error_gain": lp.error_gain,
        "delta_gain": lp.delta_gain,
        "output_scale": lp.output_scale,
        "units": f"{unit} for e, {unit} per sample for \u0394e",
    }
