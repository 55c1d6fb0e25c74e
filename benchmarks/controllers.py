"""Compute time of one control step: the model-based controllers side by side with the PID.

    .venv/bin/python benchmarks/controllers.py [--steps 3000] [--scenario pid-tuning] [--identifier DIR/model_extended.json]

Systems, each behind ``step(measurement, reference, dt)`` and each fed the same recorded
measurements and references (a PID flight of ``--scenario``; the recorded reference gets a
preview of the coming samples, so the predictive controllers work as with a known path):

- ``hnfn_mpc``: HNFN rollout from the measurement + responses, the condensed QP, OSQP update
  and solve (warm-started), and the on-line identifier's adapting step;
- ``hnfn_2dof``: held-input rollout + responses, the 3 × 3 Newton step, the identifier's step;
- ``pid``: the shipped PID.

With ``--tracking N`` it instead runs a paired tracking check over N seeds (see
:func:`tracking_check`): the same controllers fly seeded, feasible (rate-limited) heading and
pitch step sequences; per condition the mean pitch and yaw RMSE and the paired ratio PID /
controller with its 95 % confidence interval (t over seeds); ``--path comparison`` flies the
comparison's own path and conditions instead (``hnfn_auv.sim.comparison``).

Each step is timed individually with ``perf_counter_ns`` after a warm-up (numba compiled),
garbage collector paused. The identifier is the extended input set fitted quickly on the
paper's excitation unless ``--identifier`` names a saved model (``hnfn-auv identify-paper --out
DIR`` writes ``DIR/model_extended.json``). Targets: MPC median ≤ 2 ms and p99 ≤ 10 ms,
2-DOF median ≤ 200 µs, at the 0.1 s control period.
"""

from __future__ import annotations

import argparse
import datetime as dt_
import gc
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def timed_steps(ctrl, meas, refs, dt, warmup=200):
    """Wall time and CPU time (this thread) of every step, µs. On a loaded machine the wall time
    includes the time the scheduler gave to other processes; the CPU time does not."""
    ctrl.reset()
    for m, r in zip(meas[:warmup], refs[:warmup]):
        ctrl.step(m, r, dt)
    ctrl.reset()
    wall = np.empty(len(meas))
    cpu = np.empty(len(meas))
    pc, tc = time.perf_counter_ns, time.thread_time_ns
    gc.disable()  # a collection pause is not the controller's time
    try:
        for k, (m, r) in enumerate(zip(meas, refs)):
            t0, c0 = pc(), tc()
            ctrl.step(m, r, dt)
            cpu[k] = tc() - c0
            wall[k] = pc() - t0
    finally:
        gc.enable()
    return wall / 1000.0, cpu / 1000.0


def quick_identifier(path: Path) -> Path:
    from hnfn_auv.ident.auv import auv_identifier, aux_of, simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    ex = paper_excitation(0)
    r1, r2 = (simulate_auv_record(veh, ex[k][1], 0.1, seed=i) for i, k in enumerate(list(ex)[:2]))
    m = auv_identifier("extended", 0.1, hnfn={"epochs": 5, "de": {"pop_size": 4, "generations": 1}})
    m.fit(r1.tau, r1.nu_meas, aux_of(m, r1), r2.tau, r2.nu_meas, aux_of(m, r2))
    m.save(path)
    return path


CONDITIONS = {
    "nominal": {},
    "hydro+50%": {"hydro_variation_pct": 50.0},
    "pumps x0.4": {"faults": [{"t": 0.0, "input": "M", "gain": 0.4}, {"t": 0.0, "input": "N", "gain": 0.4}]},
}


def step_sequence(seed: int, duration: float = 160.0) -> dict:
    """A seeded scenario: four heading steps of 20-90 deg and pitch steps within ±10 deg, 0.8 m/s,
    through rate-limited second-order filters (a reference no controller shapes), small sensor noise."""
    rng = np.random.default_rng(seed)
    steps, psi = [{"t": 0.0, "heading_deg": 0.0, "pitch_deg": 0.0, "speed": 0.8}], 0.0
    for i in range(4):
        psi += float(rng.choice([-1, 1]) * rng.uniform(20, 90))
        steps.append({"t": 10.0 + 37.5 * i, "heading_deg": psi, "pitch_deg": float(rng.uniform(-10, 10)), "speed": 0.8})
    return {"name": f"mbc-steps-{seed}", "vehicle": "unsw-canberra", "duration": duration, "control_period": 0.1,
            "integration_step": 0.01, "seed": seed,
            "initial": {"position": [0, 0, 20], "attitude_deg": [0, 0, 0], "velocity": [0.8, 0, 0]},
            "guidance": {"kind": "schedule", "steps": steps,
                         "heading_filter": {"natural_frequency": 0.5, "damping": 1.0, "max_rate_deg": 5.0},
                         "pitch_filter": {"natural_frequency": 0.5, "damping": 1.0, "max_rate_deg": 3.0}},
            "sensors": {"attitude_noise_deg": 0.05, "rate_noise_deg_s": 0.05, "velocity_noise": 0.005}}


def comparison_path_check(n_seeds: int, ident: Path, conditions=("nominal", "noise_5pct", "pump_x0.4", "hydro_plus_50pct")) -> None:
    """The same paired check on the comparison's own path and conditions (``hnfn_auv.sim.comparison``:
    planned feasible reference with its preview, LOS corrections), with the shipped PID and the
    model-based controllers' untuned defaults: a smoke check of the wiring, not the comparison."""
    from scipy import stats

    from hnfn_auv.control import ControllerContext, load_controller
    from hnfn_auv.control.model_based import build_hnfn_2dof
    from hnfn_auv.control.mpc import build_hnfn_mpc
    from hnfn_auv.sim import run_closed_loop
    from hnfn_auv.sim.comparison import ComparisonConfig, condition_scenario
    from hnfn_auv.vehicle import load_vehicle

    cfg = ComparisonConfig()
    ctx = ControllerContext.from_vehicle(load_vehicle("unsw-canberra"), 0.1)
    makers = {"pid": lambda: load_controller("pid", ctx), "hnfn_2dof": lambda: build_hnfn_2dof(ident, ctx),
              "hnfn_mpc": lambda: build_hnfn_mpc(ident, ctx)}
    print(f"# paired check on {cfg.base_scenario} ({cfg.duration:g} s), {dt_.date.today().isoformat()}, {n_seeds} seeds")
    for cond in conditions:
        res = {name: {"pitch_rmse_deg": [], "yaw_rmse_deg": []} for name in makers}
        for seed in range(n_seeds):
            sc = condition_scenario(cond, seed, cfg)
            for name, make in makers.items():
                m = run_closed_loop(sc, make(), progress=False).metrics
                for key in res[name]:
                    res[name][key].append(m[key])
        _print_paired(cond, res, n_seeds, stats)


def _print_paired(cond, res, n_seeds, stats) -> None:
    for name in res:
        cells = []
        for key in ("pitch_rmse_deg", "yaw_rmse_deg"):
            v = np.array(res[name][key])
            ratio = np.array(res["pid"][key]) / v
            h = stats.t.ppf(0.975, n_seeds - 1) * ratio.std(ddof=1) / np.sqrt(n_seeds) if n_seeds > 1 else np.nan
            cells.append(f"{key[:5]} {v.mean():.3f} deg, PID/this {ratio.mean():.2f} [{ratio.mean() - h:.2f}, {ratio.mean() + h:.2f}]")
        print(f"{cond:<17} {name:<10} " + "; ".join(cells), flush=True)


def tracking_check(n_seeds: int, ident: Path) -> None:
    from scipy import stats

    from hnfn_auv.control import ControllerContext, load_controller
    from hnfn_auv.control.model_based import build_hnfn_2dof
    from hnfn_auv.control.mpc import build_hnfn_mpc
    from hnfn_auv.sim import run_closed_loop
    from hnfn_auv.sim.scenario import scenario_from_dict
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    ctx = ControllerContext.from_vehicle(veh, 0.1)
    makers = {"pid": lambda: load_controller("pid", ctx), "hnfn_2dof": lambda: build_hnfn_2dof(ident, ctx),
              "hnfn_mpc": lambda: build_hnfn_mpc(ident, ctx)}
    print(f"# paired tracking check, {dt_.date.today().isoformat()}, {n_seeds} seeds, seeded heading/pitch step sequences "
          f"(rate-limited filters), RMSE against the filtered reference")
    for cond, extra in CONDITIONS.items():
        res = {name: {"pitch_rmse_deg": [], "yaw_rmse_deg": []} for name in makers}
        for seed in range(n_seeds):
            sc = scenario_from_dict({**step_sequence(seed), **extra})
            for name, make in makers.items():
                m = run_closed_loop(sc, make(), progress=False).metrics
                for key in res[name]:
                    res[name][key].append(m[key])
        _print_paired(cond, res, n_seeds, stats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--scenario", default="pid-tuning")
    ap.add_argument("--identifier", default=None, help="identified model JSON (default: a quick fit of the extended set)")
    ap.add_argument("--horizon", type=int, default=None, help="MPC horizon (default: the controller's)")
    ap.add_argument("--tracking", type=int, default=0, metavar="N", help="run the paired tracking check over N seeds instead")
    ap.add_argument("--path", choices=("steps", "comparison"), default="steps",
                    help="tracking check on seeded step sequences or on the comparison's path and conditions")
    args = ap.parse_args()
    if args.tracking:
        tmp = tempfile.TemporaryDirectory()
        ident = Path(args.identifier) if args.identifier else quick_identifier(Path(tmp.name) / "model_extended.json")
        (tracking_check if args.path == "steps" else comparison_path_check)(args.tracking, ident)
        return

    from hnfn_auv.control import ControllerContext, Measurement, Reference, load_controller
    from hnfn_auv.control.base import ReferencePreview
    from hnfn_auv.control.model_based import build_hnfn_2dof
    from hnfn_auv.control.mpc import build_hnfn_mpc
    from hnfn_auv.control.supervisor import Supervised
    from hnfn_auv.sim import load_scenario, run_closed_loop
    from hnfn_auv.vehicle import load_vehicle

    sc = load_scenario(args.scenario)
    veh = load_vehicle(sc.vehicle)
    dt = sc.control_period
    ctx = ControllerContext.from_vehicle(veh, dt)
    pid = load_controller("pid", ctx)
    res = run_closed_loop(sc, pid, progress=False, vehicle=veh, metrics=False)
    c = res.columns
    n = min(args.steps, c["t"].shape[0])
    from hnfn_auv.vehicle.sensors import MEAS_NAMES as names  # the one channel table
    Y = np.column_stack([c[f"meas_{k}"] for k in names])
    F = np.column_stack([c[f"fresh_{k}"] for k in names])
    N = c["t"].shape[0]
    P = 40  # preview samples

    def preview(k):
        idx = np.minimum(np.arange(k + 1, k + 1 + P), N - 1)
        return ReferencePreview(dt, c["theta_d"][idx].astype(float), c["psi_d"][idx].astype(float), c["speed_d"][idx].astype(float))

    meas = [Measurement(float(c["t"][k]), Y[k].copy(), F[k].copy()) for k in range(n)]
    refs = [Reference(float(c["t"][k]), float(c["psi_d"][k]), float(c["theta_d"][k]), float(c["nav_along_track_error"][k]),
                      float(c["speed_d"][k]), preview=preview(k)) for k in range(n)]

    t0 = time.perf_counter()
    tmp = tempfile.TemporaryDirectory()
    ident = Path(args.identifier) if args.identifier else quick_identifier(Path(tmp.name) / "model_extended.json")
    setup = time.perf_counter() - t0
    mpc_settings = {} if args.horizon is None else {"horizon": args.horizon}
    systems = {
        "hnfn_mpc": build_hnfn_mpc(ident, ctx, mpc_settings),
        "hnfn_2dof": build_hnfn_2dof(ident, ctx),
        # the same without the state estimate and adaptation guard (control/estimation.py)
        "mpc_raw": build_hnfn_mpc(ident, ctx, {**mpc_settings, "estimator": {"enabled": False, "guard_adaptation": False}}),
        "2dof_raw": build_hnfn_2dof(ident, ctx, {"estimator": {"enabled": False, "guard_adaptation": False}}),
        # without the water-current estimate (control/estimation.py: CurrentEstimator, on by default as "auto")
        "mpc_nocur": build_hnfn_mpc(ident, ctx, {**mpc_settings, "current": {"enabled": False}}),
        "2dof_nocur": build_hnfn_2dof(ident, ctx, {"current": {"enabled": False}}),
        # with the backbone adaptation (control/backbone.py, an option)
        "mpc_bb": build_hnfn_mpc(ident, ctx, {**mpc_settings, "backbone": {"enabled": True}}),
        "2dof_bb": build_hnfn_2dof(ident, ctx, {"backbone": {"enabled": True}}),
        # supervised as in the shipped files and the comparison (control/supervisor.py; the PID its fallback, stepped too).
        # In this replay the measurements do not respond to the controller's commands: its trust check rejects and the
        # supervisor hands over, so these rows time the shadow path, not a supervised flight (docs/benchmarks.md)
        "2dof_sup": Supervised(build_hnfn_2dof(ident, ctx), load_controller("pid", ctx)),
        "mpc_sup": Supervised(build_hnfn_mpc(ident, ctx, mpc_settings), load_controller("pid", ctx)),
        "pid": pid,
    }
    print(f"# controller step time, {dt_.date.today().isoformat()}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, {n} steps of a PID flight of {sc.name} (identifier {'given' if args.identifier else 'quick fit'}, "
          f"setup {setup:.1f} s), MPC horizon {systems['hnfn_mpc'].H}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'system':<12} {'median us':>10} {'p99 us':>10} {'max us':>10} {'CPU median':>11} {'CPU p99':>10} {'median / period':>16}")
    for name, ctrl in systems.items():
        us, cpu = timed_steps(ctrl, meas, refs, dt)
        med, p99, mx = np.median(us), np.percentile(us, 99), us.max()
        print(f"{name:<12} {med:10.1f} {p99:10.1f} {mx:10.1f} {np.median(cpu):11.1f} {np.percentile(cpu, 99):10.1f} {med / (dt * 1e6):16.2e}")
    st = systems["hnfn_mpc"].stats()
    print(f"# MPC: {st['qp_fallbacks']} QP fallbacks in {st['steps']} steps")


if __name__ == "__main__":
    main()
