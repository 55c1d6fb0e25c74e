"""Grey-box Fossen identification: speed of the two stages on a 10-minute 10 Hz log, and the
grey-box fit against ARX and the HNFN on the real logs.

    .venv/bin/python benchmarks/greybox.py speed [--minutes 10]
    .venv/bin/python benchmarks/greybox.py real --data-dir DIR   (or HNFN_AUV_DATA=DIR)

``speed``: a BlueROV2 Heavy whose centre of buoyancy sits 3 cm above the CG is the truth; the
start file has every added-mass and damping coefficient 30 % too high; random smoothed commands on
X, Y, Z, N, 2 % noise. Times the least-squares stage and the output-error stage of
``identify_fossen`` (numba compiled and warmed up on a short record first) beside the ARX fit of
the same record (least squares, orders chosen on a second part) as the baseline, and reports the
coefficient errors.

``plant``: is 0.9 × ARX attainable on our plant's records at all? The six-sub-model benchmark's
records (``benchmarks/ident_auv.py --only auv``: the paper's excitation on the UNSW Canberra AUV,
data sets 1 and 2 for estimation, the validation record in free run against the noise-free
velocities from the same first 4 samples). Three models of the true structure: the true plant
itself (the floor), the grey-box Fossen fit (``identify_fossen`` on sets 1 + 2, from the vehicle
file's structure with every added-mass and damping coefficient 30 % off, alternately
high and low: not the true values) and, beside them, ARX(4, 4) fitted on sets 1 + 2 (the baseline main's
cross-validation chooses). Prints the free-run RMSE per channel and each ratio to ARX.

``real``: ``hnfn-auv identify-fossen`` on the Slocum glider dive and the KVLCC2 20/10 zig-zag with
the start files in benchmarks/vehicles/ (HNFN and ARX on the same held-out last 20 %). DIR holds
``slocum_glider_kolumbo_2019/`` and ``kvlcc2_simman2008_free_running/`` (see docs/benchmarks.md for
where to download them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _vehicles():
    from hnfn_auv.vehicle import Vehicle, load_vehicle
    from hnfn_auv.vehicle.schema import VehicleFile

    base = load_vehicle("bluerov2-heavy").spec.model_dump(mode="python", exclude_none=True)
    base["rigid_body"]["r_b"]["value"] = [0.0, 0.0, -0.03]
    truth = Vehicle(VehicleFile.model_validate(base))
    start = json.loads(json.dumps(base))
    for k, num in {**start["added_mass"]["coefficients"], **start["damping"]["coefficients"]}.items():
        num["value"] *= 1.3
    return truth, Vehicle(VehicleFile.model_validate(start))


def speed(minutes: float) -> None:
    from hnfn_auv.ident.arx import ARXModel
    from hnfn_auv.ident.greybox import identify_fossen, simulate_record

    truth, start = _vehicles()
    amp = [60.0, 50.0, 60.0, 0.0, 0.0, 8.0]
    warm, _ = simulate_record(truth, amp, 30.0, 0.1, seed=5)
    identify_fossen([warm], start, max_nfev=2)  # compile and warm up
    rec, _ = simulate_record(truth, amp, 60.0 * minutes, 0.1, seed=1)
    t0 = time.perf_counter()
    res = identify_fossen([rec], start)
    wall = time.perf_counter() - t0
    n2 = rec.n // 2
    Y = rec.Y[:, 6:12]
    t0 = time.perf_counter()
    ARXModel.select(Y[:n2], rec.U[:n2], Y[n2:], rec.U[n2:])
    t_arx = time.perf_counter() - t0
    true = {**truth.spec.added_mass.coefficients, **truth.spec.damping.coefficients}
    errs = {p.name: abs(p.value / float(true[p.name].value) - 1.0) for p in res.params
            if p.name in true and float(true[p.name].value) != 0.0 and p.status == "estimated"}
    print(f"# {time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, python {sys.version.split()[0]}, "
          f"{os.cpu_count()} cores")
    print(f"log: {minutes:g} min at 10 Hz = {rec.n} samples, {len([p for p in res.params if p.status == 'estimated'])} "
          f"parameters estimated")
    print(f"least-squares stage:  {res.timing_s['least_squares']:.2f} s (target <= 2 s)")
    print(f"output-error stage:   {res.timing_s['output_error']:.2f} s (target <= 60 s), "
          f"{res.oe_info.get('nfev')} evaluations")
    print(f"identify_fossen total {wall:.2f} s; ARX fit + order selection (baseline) {t_arx:.2f} s")
    print(f"coefficient errors (estimated, non-zero truth): max {100 * max(errs.values()):.2f} %, "
          f"median {100 * float(np.median(list(errs.values()))):.2f} %")


def real(data_dir: Path, only: str | None = None) -> None:
    from hnfn_auv.ident.greybox import identify_fossen_logs
    from hnfn_auv.ident.logs import load_log
    from hnfn_auv.vehicle import load_vehicle

    runs = {
        "glider": dict(
            path=data_dir / "slocum_glider_kolumbo_2019" / "glider_data.csv", vehicle=HERE / "vehicles" / "slocum-g3.toml",
            kw=dict(inputs="X=mot_pwr,Z=pump_vol,M=batt_pos", outputs="u,w,q,theta=pitch", time="time",
                    units={"theta": "deg"}, limits={"w": (-3.0, 3.0), "u": (-3.0, 3.0)})),
        "kvlcc2": dict(
            path=data_dir / "kvlcc2_simman2008_free_running" / "hsva" / "HSVA_CPMC_KVLCC2_Z_20_10_P.dat",
            vehicle=HERE / "vehicles" / "kvlcc2-hsva.toml",
            kw=dict(inputs="X=rev,delta=delta", outputs="u,v,r", time="time", dt=0.5, sep="whitespace", skip_rows=4,
                    # the 7th column is the yaw rate (d psi/dt = 1.002 x it, correlation 1.000) and the
                    # 8th the roll rate (its integral follows the u r heel, correlation 0.81); the
                    # catalog the data came with has the two swapped (docs/benchmarks.md)
                    names="time,x0,y0,psi,u,v,r,p,delta,rev,thrust,torque".split(","),
                    units={"r": "deg/s", "delta": "deg"})),
    }
    print(f"# {time.strftime('%Y-%m-%d')}")
    for name, r in runs.items():
        if only and name != only:
            continue
        if not r["path"].exists():
            print(f"{name}: {r['path']} not found; skipped")
            continue
        log = load_log(r["path"], **r["kw"])
        start = load_vehicle(r["vehicle"])
        t0 = time.perf_counter()
        run = identify_fossen_logs([log], start, progress=None)
        print(f"\n## {name} ({time.perf_counter() - t0:.1f} s; held-out {run.held_out.n} samples)")
        rm = run.metrics["free_run_rmse"]
        chans = list(next(iter(rm.values())).keys())
        print("| free run, RMSE | " + " | ".join(chans) + " |")
        print("|---|" + "---|" * len(chans))
        for model, row in rm.items():
            print(f"| {model} | " + " | ".join(f"{row[c]:.4g}" for c in chans) + " |")
        print("validation std: " + ", ".join(f"{c} {v:.4g}" for c, v in run.metrics["validation_std"].items()))
        for note in run.result.notes:
            print(f"note: {note}")
        for p in run.result.params:
            print(f"  {p.key:32s} start {p.start:10.4g} fitted {p.value:10.4g} se {p.se:9.2g}  {p.status}")


def _plant_record(rec, name: str):
    """A :class:`~hnfn_auv.ident.auv.AUVRecord` as a grey-box record: φ, θ and the six velocities
    measured (positions and heading not logged)."""
    from hnfn_auv.ident.greybox import GreyBoxRecord

    Y = np.full((rec.t.size, 12), np.nan)
    Y[:, 3:5] = rec.att_meas
    Y[:, 6:12] = rec.nu_meas
    return GreyBoxRecord(name, rec.t.copy(), rec.dt, rec.tau.copy(), Y)


def plant(perturb: float = 0.3) -> dict:
    from hnfn_auv.ident.arx import ARXModel
    from hnfn_auv.ident.auv import simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.ident.greybox import free_run, identify_fossen
    from hnfn_auv.ident.metrics import NU_NAMES, rmse
    from hnfn_auv.vehicle import Vehicle, load_vehicle
    from hnfn_auv.vehicle.schema import VehicleFile

    truth = load_vehicle("unsw-canberra")
    recs = {k: simulate_auv_record(truth, tau, 0.1, seed=i + 1) for i, (k, (t, tau)) in enumerate(paper_excitation(0).items())}
    r1, r2, rv = recs["set1"], recs["set2"], recs["validation"]
    base = truth.spec.model_dump(mode="python", exclude_none=True)
    start = json.loads(json.dumps(base))
    # every hydrodynamic coefficient 30 % off (alternating sign so no common scale recovers it)
    # and the centre of buoyancy moved: the structure of the vehicle file, not its values
    for i, (k, num) in enumerate(sorted({**start["added_mass"]["coefficients"], **start["damping"]["coefficients"]}.items())):
        num["value"] *= 1.0 + (perturb if i % 2 == 0 else -perturb)
    start_v = Vehicle(VehicleFile.model_validate(start))
    k0 = 4
    deg = np.array([1, 1, 1, 180 / np.pi, 180 / np.pi, 180 / np.pi])
    out: dict = {}

    def score(P):
        return {n: float(rmse(rv.nu[k0:, j] * deg[j], P[k0:, j] * deg[j])) for j, n in enumerate(NU_NAMES)}

    gv = _plant_record(rv, "validation")
    out["true plant"] = score(free_run(truth, gv)[:, 6:12])
    out["start file (perturbed)"] = score(free_run(start_v, gv)[:, 6:12])
    t0 = time.perf_counter()
    res = identify_fossen([_plant_record(r1, "set1"), _plant_record(r2, "set2")], start_v)
    fit_s = time.perf_counter() - t0
    out["grey-box Fossen fit"] = score(free_run(res.fitted, gv)[:, 6:12])
    arx = ARXModel(4, 4).fit([r1.nu_meas, r2.nu_meas], [r1.tau, r2.tau])
    out["ARX (4, 4)"] = score(arx.simulate(rv.nu_meas, rv.tau, "free_run", n_initial=k0))
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {os.getloadavg()[0]:.1f}; grey-box fit {fit_s:.1f} s")
    print("| free run, RMSE (u, v, w m/s; p, q, r deg/s) | " + " | ".join(NU_NAMES) + " |")
    print("|---|" + "---|" * len(NU_NAMES))
    for name, row in out.items():
        print(f"| {name} | " + " | ".join(f"{row[c]:.4g}" for c in NU_NAMES) + " |")
    for name, row in out.items():
        if name != "ARX (4, 4)":
            print(f"| {name} / ARX | " + " | ".join(f"{row[c] / out['ARX (4, 4)'][c]:.3f}" for c in NU_NAMES) + " |")
    for note in res.notes:
        print(f"note: {note}")
    for p in res.params:
        print(f"  {p.key:32s} start {p.start:10.4g} fitted {p.value:10.4g} se {p.se:9.2g}  {p.status}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--minutes", type=float, default=10.0)
    pl = sub.add_parser("plant")
    pl.add_argument("--perturb", type=float, default=0.3, help="relative error of every start coefficient")
    pl.add_argument("--json", type=Path, default=None)
    r = sub.add_parser("real")
    r.add_argument("--data-dir", type=Path, default=os.environ.get("HNFN_AUV_DATA"))
    r.add_argument("--only", choices=("glider", "kvlcc2"), default=None, help="run one of the two logs")
    a = ap.parse_args()
    if a.what == "speed":
        speed(a.minutes)
    elif a.what == "plant":
        res = plant(a.perturb)
        if a.json:
            from hnfn_auv.io import write_json

            write_json(a.json, res)
    else:
        if a.data_dir is None:
            ap.error("give --data-dir or set HNFN_AUV_DATA")
        real(Path(a.data_dir), a.only)


if __name__ == "__main__":
    main()
