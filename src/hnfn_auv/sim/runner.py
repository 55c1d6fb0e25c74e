"""The closed-loop runner: plant, sensors, current, guidance and a controller (the paper's Fig. 12).

At each control step k (t_k = k dt):

1. the sensors sample the true state x(t_k)                      -> Measurement(t_k, y, fresh)
2. guidance turns the *measured* position into desired angles    -> Reference
3. the controller returns its command (any object with the Controller interface)
4. the command is clipped to the actuator limits and held over [t_k, t_k + dt] while the
   compiled kernel ``rk4_advance`` integrates the plant with RK4 substeps of ``h``.

The controller sees nothing but the Measurement and the Reference. Actuator faults swap the
kernel's parameter array at their start time; the current is sampled once per control period.

A run stops early when the kernel reports a non-finite state or the Euler singularity, when
|theta| exceeds the scenario's divergence limit, or when the controller returns a non-finite
command; the time series up to that point is kept and the reason is in ``message``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hnfn_auv.control.base import Controller, ControllerContext, Measurement, Reference, ReferencePreview, load_controller
from hnfn_auv.guidance import WaypointPath, wrap_angle
from hnfn_auv.vehicle.sensors import MEAS_INDEX, MEAS_NAMES  # the channel table

from .closed_loop import STOP_COMMAND, STOP_PITCH, STOP_PLANT, can_compile
from .scenario import Scenario, build_guidance, build_path, load_scenario

__all__ = ["Plant", "RunResult", "build_plant", "make_controller", "preview_steps", "reference_from_guidance", "run_closed_loop", "save_run"]



_IX, _IY, _IZ, _ITHETA = MEAS_INDEX["x"], MEAS_INDEX["y"], MEAS_INDEX["z"], MEAS_INDEX["theta"]


@dataclass
class Plant:
    """Everything the runner needs from the vehicle side of a scenario."""

    vehicle: Any
    params_schedule: list[tuple[float, np.ndarray]]  # (start time, kernel parameters), sorted
    sensors: Any
    current: Any
    x0: np.ndarray


def build_plant(scenario: Scenario, vehicle=None) -> Plant:
    """Vehicle (with hydrodynamic variation and faults), sensors, current and initial state."""
    from hnfn_auv.vehicle import Current, SensorSuite, load_vehicle

    from .scenario import vehicle_variant

    veh = load_vehicle(scenario.vehicle) if vehicle is None else vehicle
    if scenario.hydro_variation_pct != 0.0:
        veh = veh.with_hydro_variation(scenario.hydro_variation_pct)
    veh = vehicle_variant(veh, scenario.damping_variation_pct, scenario.cg_shift, scenario.name)
    names = tuple(veh.input_names)
    gains = np.ones(len(names))
    schedule = [(0.0, np.ascontiguousarray(veh.params, dtype=float))]
    for f in sorted(scenario.faults, key=lambda f: f.t):
        if f.input not in names:
            raise ValueError(f"scenario {scenario.name}: fault input {f.input!r} is not an input of {veh.name} {names}")
        gains = gains.copy()
        gains[names.index(f.input)] = f.gain
        schedule.append((f.t, np.ascontiguousarray(veh.with_actuator_gain(gains).params, dtype=float)))
    periods, std = scenario.sensors.per_channel()
    sensors = SensorSuite(periods=periods, noise_std=std, seed=scenario.seed)
    c = scenario.current
    if c.kind == "none":
        current = Current.constant((0.0, 0.0, 0.0))
    elif c.kind == "constant":
        current = Current.constant(c.velocity_ned)
    else:
        current = Current.gauss_markov(c.velocity_ned, c.sigma, tau=c.tau, seed=scenario.seed + 7919)
    path = build_path(scenario)
    ini = scenario.initial
    pos = ini.position
    if pos is None:
        pos = tuple(path.waypoints[0]) if path is not None else (0.0, 0.0, 0.0)
    if ini.attitude_deg is not None:
        att = tuple(math.radians(a) for a in ini.attitude_deg)
    elif path is not None and scenario.guidance.kind == "feasible":
        att = (0.0, -float(path.slope[0]), float(path.azimuth[0]))  # aligned with the first leg
    elif path is not None:
        att = (0.0, 0.0, float(path.azimuth[0]))
    else:
        g = scenario.guidance
        att = (0.0, 0.0, math.radians(g.steps[0].heading_deg)) if hasattr(g, "steps") else (0.0, 0.0, 0.0)
    x0 = veh.initial_state(eta0=[*pos, *att], nu0=[*ini.velocity, 0.0, 0.0, 0.0])
    return Plant(veh, schedule, sensors, current, x0)


def make_controller(spec, scenario: Scenario, vehicle=None) -> Controller:
    """A controller from a shipped name (``pid``), a controller file path, or an object (returned as is)."""
    if not isinstance(spec, (str, Path)):
        return spec
    if vehicle is None:
        from hnfn_auv.vehicle import load_vehicle

        vehicle = load_vehicle(scenario.vehicle)
    ctx = ControllerContext.from_vehicle(vehicle, scenario.control_period, scenario=scenario.name)
    return load_controller(spec, ctx)


def preview_steps(controller, guidance) -> int:
    """How many planned samples the controller gets in ``Reference.preview``: 0 unless the guidance
    knows its future (a planned reference); then the controller's ``preview_steps`` or PREVIEW_STEPS."""
    return int(getattr(controller, "preview_steps", PREVIEW_STEPS)) if hasattr(guidance, "preview") else 0


def reference_from_guidance(t: float, g, guidance=None, n_preview: int = 0, dt: float = 0.0) -> Reference:
    """The controller's :class:`Reference` from a guidance output, with ``n_preview`` planned samples
    at t + dt, t + 2 dt, ... from ``guidance`` (shared with the HIL controller client)."""
    ref = Reference(t, g.psi_d, g.theta_d, g.along_track_error, g.speed_d, g.r_d, g.q_d, g.cross_track_error, g.depth_error)
    if n_preview:
        p = guidance.preview(t, n_preview)
        ref.preview = ReferencePreview(dt, p["theta"], p["psi"], p["speed"], float(getattr(g, "theta_ref", math.nan)),
                                       float(getattr(g, "psi_ref", math.nan)))
    return ref


@dataclass
class RunResult:
    scenario: Scenario
    columns: dict[str, np.ndarray]
    metrics: dict[str, Any]
    diverged: bool
    message: str
    path: WaypointPath | None
    controller_name: str = ""
    wall_time: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(self.columns["t"].shape[0])


def run_closed_loop(
    scenario: Scenario | str | Path,
    controller,
    progress: bool = True,
    *,
    vehicle=None,
    metrics: bool = True,
    plant: Plant | None = None,
    compiled: bool | None = None,
) -> RunResult:
    """Fly ``controller`` through ``scenario``; returns the time series, metrics and status.

    ``plant``: a plant built by :func:`build_plant` for this scenario (e.g. with its sensors
    wrapped, as the HIL plant server does); default: built here. ``compiled``: fly the compiled
    closed loop (:mod:`hnfn_auv.sim.closed_loop`; the same run, faster) when the controller,
    guidance and sensors allow it (``None``, the default), always (``True``: an error if they do
    not) or never (``False``: the Python loop)."""
    from hnfn_auv.vehicle.kernels import rk4_advance

    from .metrics import compute_metrics

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if plant is None:
        plant = build_plant(scenario, vehicle)
    veh = plant.vehicle
    from .scenario import ScenarioError, check_run_size

    try:
        check_run_size(scenario.duration, scenario.control_period)
    except ValueError as exc:
        raise ScenarioError(f"scenario {scenario.name}: {exc}") from None
    controller = make_controller(controller, scenario, veh)
    if vehicle is None:
        from hnfn_auv.vehicle import load_vehicle

        vehicle = load_vehicle(scenario.vehicle)
    if scenario.link is not None:  # the controller behind an impaired link (sim.link), with its own guidance
        from .link import LinkedController

        lk = scenario.link
        controller = LinkedController(controller, build_guidance(scenario, vehicle), lk.impairment(scenario.seed),
                                      scenario.control_period, veh.input_min, veh.input_max, lk.command_window,
                                      lk.failsafe_timeout)
    guid = build_guidance(scenario, vehicle)  # a planned reference uses the nominal vehicle's limits
    path = build_path(scenario)
    sensors, current = plant.sensors, plant.current
    controller.reset()
    guid.reset()
    sensors.reset()

    dt = float(scenario.control_period)
    h = float(scenario.integration_step)
    n = scenario.n_steps
    n_in = len(veh.input_names)
    umin = np.asarray(veh.input_min, dtype=float)
    umax = np.asarray(veh.input_max, dtype=float)
    theta_lim = math.radians(scenario.divergence.max_pitch_deg)
    sched = plant.params_schedule
    seg = 0
    params = sched[0][1]
    const_current = bool(current.is_constant)
    cur = np.ascontiguousarray(current.velocity_ned(0.0), dtype=float)

    X = np.full((n, veh.state_size), np.nan)
    Y = np.full((n, 12), np.nan)
    FRESH = np.zeros((n, 12), dtype=bool)
    U_RAW = np.full((n, n_in), np.nan)
    U = np.full((n, n_in), np.nan)
    G = np.full((n, 13), np.nan)  # psi_d theta_d r_d q_d speed_d s_ref dist along cross depth leg psi_ref theta_ref
    # (the guidance kernels' output row, hnfn_auv.guidance.kernels.GO_*)
    C = np.zeros((n, 3))

    # guidance that knows its future (a planned reference) gives the next samples in Reference.preview
    # (``preview_steps`` of them, PREVIEW_STEPS unless the controller says otherwise)
    n_preview = preview_steps(controller, guid)
    x = np.ascontiguousarray(plant.x0, dtype=float).copy()
    x_next = np.empty_like(x)
    u_cmd = np.empty(n_in)
    message, diverged, k_done = "completed", False, n

    bar = None
    every = max(1, n // 100)
    t_wall = time.perf_counter()
    use_compiled = can_compile(controller, guid, sensors, n_in, n_preview) if compiled is None else bool(compiled)
    if use_compiled:  # the same loop in one kernel (sim.closed_loop); the progress bar is not needed
        if not can_compile(controller, guid, sensors, n_in, n_preview):
            raise ValueError(f"compiled=True: no compiled closed loop for {type(controller).__name__} with "
                             f"{type(guid).__name__} and {type(sensors).__name__}")
        message, diverged, k_done = _run_compiled(plant, controller, guid, sensors, current, n, dt, h, theta_lim,
                                                  umin, umax, X, Y, FRESH, U_RAW, U, G, C, veh.name,
                                                  scenario.divergence.max_pitch_deg)
        progress = False
    elif bar is None and progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn(f"fly {scenario.name}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), transient=True)
        bar.start()
        task = bar.add_task("run", total=n)
    try:
        for k in range(n if not use_compiled else 0):
            t = k * dt
            while seg + 1 < len(sched) and t + 1e-9 >= sched[seg + 1][0]:
                seg += 1
                params = sched[seg][1]
            y, fresh = sensors.measure(t, x)
            g = guid.update(t, y[_IX], y[_IY], y[_IZ], dt)
            ref = reference_from_guidance(t, g, guid, n_preview, dt)
            u = controller.step(Measurement(t, y, fresh), ref, dt)
            X[k] = x
            Y[k] = y
            FRESH[k] = fresh
            U_RAW[k] = u
            G[k] = (g.psi_d, g.theta_d, g.r_d, g.q_d, g.speed_d, g.s_ref, g.distance, g.along_track_error, g.cross_track_error,
                    g.depth_error, g.leg, g.psi_ref, g.theta_ref)
            if not math.isfinite(float(np.add.reduce(u))):  # NaN or inf in any component
                message, diverged, k_done = _command_message(u, t), True, k + 1
                break
            np.minimum(np.maximum(u, umin), umax, out=u_cmd)
            U[k] = u_cmd
            if not const_current:
                cur = np.ascontiguousarray(current.velocity_ned(t), dtype=float)
            C[k] = cur
            status = rk4_advance(params, x, u_cmd, cur, dt, h, x_next)
            if status != 0:
                from hnfn_auv.vehicle import SimulationDiverged

                err = SimulationDiverged(t, x_next, status, veh.name)
                message, diverged, k_done = f"stopped: {err}", True, k + 1
                break
            if abs(x_next[_ITHETA]) > theta_lim:
                message = _pitch_message(x_next[_ITHETA], scenario.divergence.max_pitch_deg, t + dt)
                diverged, k_done = True, k + 1
                break
            x, x_next = x_next, x
            if bar is not None and k % every == 0:
                bar.update(task, completed=k)
    finally:
        if bar is not None:
            bar.stop()
    wall = time.perf_counter() - t_wall

    sl = slice(0, k_done)
    cols: dict[str, np.ndarray] = {"t": np.arange(k_done) * dt}
    for i, nm in enumerate(MEAS_NAMES):
        cols[nm] = X[sl, i]
    for i, nm in enumerate(veh.input_names):
        cols[f"act_{nm}"] = X[sl, 12 + i]
    for i, nm in enumerate(MEAS_NAMES):
        cols[f"meas_{nm}"] = Y[sl, i]
        cols[f"fresh_{nm}"] = FRESH[sl, i]
    for i, nm in enumerate(veh.input_names):
        cols[f"cmd_{nm}"] = U[sl, i]
        cols[f"cmd_raw_{nm}"] = U_RAW[sl, i]
    for i, nm in enumerate(("psi_d", "theta_d", "r_d", "q_d", "speed_d", "s_ref")):
        cols[nm] = G[sl, i]
    cols["leg"] = G[sl, 10].astype(np.int64)
    cols["psi_ref"] = np.where(np.isfinite(G[sl, 11]), G[sl, 11], G[sl, 0])
    cols["theta_ref"] = np.where(np.isfinite(G[sl, 12]), G[sl, 12], G[sl, 1])
    plan = getattr(guid, "plan", None)
    cols["turning"] = (plan.turning()[:k_done] if plan is not None else _turn_windows(cols["t"], cols["leg"]))
    cols["nav_distance"] = G[sl, 6]
    cols["nav_along_track_error"] = G[sl, 7]
    cols["nav_cross_track_error"] = G[sl, 8]
    cols["nav_depth_error"] = G[sl, 9]
    # true errors (from the true state, not from the navigation), against the controller-independent
    # reference (LOS: the command itself; a planned reference: the plan)
    cols["pitch_error"] = cols["theta_ref"] - cols["theta"]
    cols["yaw_error"] = wrap_angle(cols["psi_ref"] - cols["psi"]) if k_done else np.zeros(0)
    if plan is not None and k_done:
        from hnfn_auv.guidance.reference import plan_errors

        pe = plan_errors(plan, X[sl, _IX:_IZ + 1])
        cols["distance"] = pe["distance"]
        cols["along_track_error"] = pe["along_track"]
        cols["cross_track_error"] = pe["cross_track"]
        cols["depth_error"] = pe["depth"]
    elif path is not None and k_done:
        pe = path.errors(cols["leg"], X[sl, _IX:_IZ + 1])
        cols["distance"] = pe["distance"]
        cols["along_track_error"] = cols["s_ref"] - pe["distance"]
        cols["cross_track_error"] = pe["cross_track"]
        cols["depth_error"] = pe["depth"]
    else:
        cols["distance"] = cols["nav_distance"]
        cols["along_track_error"] = cols["nav_along_track_error"]
        cols["cross_track_error"] = cols["nav_cross_track_error"]
        cols["depth_error"] = cols["nav_depth_error"]
    for i, nm in enumerate(("current_n", "current_e", "current_d")):
        cols[nm] = C[sl, i]

    name = getattr(controller, "name", type(controller).__name__)
    res = RunResult(scenario, cols, {}, diverged, message, path, str(name), wall, {"limits": (umin.tolist(), umax.tolist())})
    if metrics:
        from .scenario import actuator_capacity

        speed = float(getattr(scenario.guidance, "speed", 0.0) or 0.0) or 1.0
        try:
            cap = actuator_capacity(vehicle, speed)
        except (ValueError, IndexError):  # a vehicle whose loops cannot be wired: no floor
            cap = None
        res.metrics = compute_metrics(res, umin, umax, tuple(veh.input_names), cap if plan is None else None)
        if plan is not None:  # a planned reference respects rate and acceleration limits below the actuators'
            res.metrics["pitch_floor_deg"] = res.metrics["yaw_floor_deg"] = 0.0
        if scenario.link is not None:
            res.metrics["link"] = dict(controller.counts)
    return res


def _run_compiled(plant, controller, guid, sensors, current, n, dt, h, theta_lim, umin, umax, X, Y, FRESH, U_RAW, U, G,
                  C, vehicle_name, max_pitch_deg):
    """The compiled closed loop on the runner's arrays; returns ``(message, diverged, steps done)``."""
    from .closed_loop import pid_los_loop

    seg_t = np.array([s[0] for s in plant.params_schedule], dtype=float)
    seg_p = np.ascontiguousarray(np.stack([s[1] for s in plant.params_schedule]), dtype=float)
    if current.is_constant:
        cur = np.broadcast_to(np.ascontiguousarray(current.velocity_ned(0.0), dtype=float), (n, 3)).copy()
    else:
        cur = np.array([current.velocity_ned(k * dt) for k in range(n)], dtype=float).reshape(n, 3)
    noise, row = sensors.noise_ahead(n)
    x_last = np.empty(X.shape[1])
    k_done, code, status, row = pid_los_loop(n, dt, h, theta_lim, seg_t, seg_p, np.ascontiguousarray(plant.x0, dtype=float),
                                             umin, umax, cur, *sensors.kernel_state(), noise, row, *guid.kernel_args(),
                                             *controller.compiled_law(), X, Y, FRESH, U_RAW, U, G, C, x_last)
    sensors.set_noise_row(row)
    t = (k_done - 1) * dt
    if code == STOP_COMMAND:
        return _command_message(U_RAW[k_done - 1], t), True, k_done
    if code == STOP_PLANT:
        from hnfn_auv.vehicle import SimulationDiverged

        return f"stopped: {SimulationDiverged(t, x_last, status, vehicle_name)}", True, k_done
    if code == STOP_PITCH:
        return _pitch_message(x_last[_ITHETA], max_pitch_deg, t + dt), True, k_done
    return "completed", False, n


def _command_message(u, t: float) -> str:
    return f"controller returned a non-finite command {np.asarray(u).tolist()} at t = {t:.2f} s"


def _pitch_message(theta: float, max_pitch_deg: float, t: float) -> str:
    return (f"stopped: |pitch| = {math.degrees(abs(float(theta))):.1f} deg exceeded the divergence limit "
            f"({max_pitch_deg} deg) at t = {t:.2f} s")


TURN_WINDOW_S = 30.0
PREVIEW_STEPS = 60

def _turn_windows(t: np.ndarray, leg: np.ndarray) -> np.ndarray:
    """LOS guidance: the samples within ``TURN_WINDOW_S`` after a leg switch (a turn's transient)."""
    turn = np.zeros(t.shape[0], dtype=bool)
    if t.size < 2:
        return turn
    for i in np.flatnonzero(np.diff(leg) != 0) + 1:
        turn |= (t >= t[i]) & (t < t[i] + TURN_WINDOW_S)
    return turn


def save_run(result: RunResult, out_dir, force: bool = False, figures: bool = True) -> dict[str, Path]:
    """Write ``timeseries.parquet``, ``metrics.json`` and the figures of a run to ``out_dir``."""
    import json

    from hnfn_auv.io import prepare_out_dir, write_json, write_parquet

    out = prepare_out_dir(out_dir, force=force)
    files = {}
    meta = {
        "scenario": result.scenario.name,
        "controller": result.controller_name,
        "message": result.message,
        "units": "SI; angles in rad, positions NED in m; cmd_* applied (clipped) commands, cmd_raw_* controller output",
        "scenario_json": json.dumps(result.scenario.model_dump(mode="json")),
    }
    files["timeseries"] = write_parquet(out / "timeseries.parquet", result.columns, metadata=meta)
    files["metrics"] = write_json(out / "metrics.json", result.metrics)
    if figures:
        from .figures import save_run_figures

        files.update(save_run_figures(result, out))
    return files
