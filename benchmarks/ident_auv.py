"""Identification benchmark: the default HNFN identifier against linear ARX and SysIdentPy.

    .venv/bin/python benchmarks/ident_auv.py [--data-dir DIR] [--json out.json] [--skip-paper] [--skip-speed]
                                             [--baseline-src DIR]

``--data-dir`` (or ``HNFN_AUV_DATA``): the folder holding the public data sets (slocum_glider_kolumbo_2019,
kvlcc2_simman2008_free_running, cascaded_tanks, silverbox; see docs/benchmarks.md for where to download them).

Protocol (fixed before the run, the same for every data set)
-------------------------------------------------------------
* HNFN = the default of ``hnfn-auv identify`` (``identify_log``): linear ARX backbone + HNFN
  residual, lags 1..4, residual candidates (fitted on one-step, SSPM-fed and free-run
  regressors) per output, each candidate also after simulation-error training (windows of 10,
  40, 160 samples, then the free run, with the stability guard, ``simerror.train_schedule``;
  within a fixed compute budget, ``crossval.CV_TRAIN_BUDGET``; the two best with a residual
  also after the antecedent stages, ``simerror.ANTECEDENT_STAGES``), all
  chosen by blocked cross-validation over the estimation record (``crossval.select_cv``: 4
  contiguous folds, free-run score on the held block from a common measured start of 4
  samples; admissible only if within 1 % of the CV-chosen ARX on every output in every fold;
  the best admissible CV score; the chosen structure refitted on the whole estimation record);
  also backbones with product terms chosen by forward selection in every fold
  (``crossval.product_options``) in the same search.
  For our plant ``fit_auv_identifier``: the same ``select_cv`` over the two estimation records
  (data sets 1 and 2, each cut into 4 blocks; without the simulation-error training,
  ``auv.AUV_CV_TRAIN``), free run from the same measured first 4 samples as ARX.
  ``--physics``: the product family, single hold-out. Nothing is set per data set.
* ARX: least squares on the records of the HNFN's final fit (the whole estimation record), orders
  (1,1)..(4,4) chosen by the same blocked cross-validation as the HNFN (``identify_log``: the pure
  backbone of lag n is ARX(n, n); the lowest order within one standard error of the best); for
  our plant the orders the paper set's cross-validation chose (``auv.arx_baseline``, fitted on
  data sets 1 and 2); for ``--physics``: ``ARXModel.select``, fitted on data set 1, orders by the
  free-run score on data set 2. "ARX (set-2 orders)": the earlier baseline, ``ARXModel.select`` (fitted
  on set 1, orders chosen on set 2), beside it.
* SysIdentPy 0.9.0 FROLS polynomial NARX (degree 2, lags 2, AIC term selection, least squares), one
  MISO model per output from the inputs and that output's own lags (not the other outputs), trained on
  sets 1 + 2 joined (it takes one record), run in ``.venv-peers`` (``benchmarks/setup_peers.sh``);
  missing → its column is empty. The JSON keeps each output's chosen terms and coefficients
  (``SysIdentPy`` → ``terms``).
* Splits: one record → contiguous 60/20/20 % (set 1 / set 2 / validation); an estimation record
  and a separate validation record → the estimation record 75/25 % (set 1 / set 2), the
  validation record whole (``identify --validation-data``).
  - glider dive (batt_pos, pump_vol, mot_pwr -> w, pitch; w outside ±3 m/s missing), KVLCC2 20/10
    zig-zag (delta -> u, v, r at 0.5 s): one record each;
  - Cascaded Tanks: uEst/yEst -> uVal/yVal; Silverbox SNLS80mV: estimation samples 40 650-90 650,
    validation = the first 40 000 (the "arrow");
  - Narendra-Parthasarathy examples 1-4 (``hnfn_accuracy.np_case``): two estimation experiments
    (2000 and 1000 samples, APRBS + uniform) and the papers' sinusoidal test input (800) as validation;
  - our plant (UNSW Canberra, paper-like APRBS): data set 1 / data set 2 / validation = the three
    excitation runs; input sets ``paper`` (the paper's regressors as the residual HNFN's premises on
    a backbone over every measured signal), ``paper-regressors`` (the paper's regressors alone) and
    ``extended``.
* Score: free-run RMSE on the validation record(s); every model starts from the same measured first
  k0 = max(4, its lags) samples and is scored from sample k0 on.
* Speed: ``hnfn-auv identify`` on a synthetic 10 000-sample, 4-input, 3-output log (CLI wall time).

Blind multi-record check (``--only kvlcc2-blind``; protocol fixed 2026-12-16 before its first run)
--------------------------------------------------------------------------------------------------
Logs of a basin no one here tuned on: KVLCC2 free-running model tests of SIMMAN 2008.
* Estimation (multi-experiment, three records, never joined): the HSVA zig-zags 10/10 and 20/10 and
  the 35/5 zig-zag (model scale, rudder delta (deg) -> u, v (m/s), r (deg/s), the yaw rate being
  the file's 7th column), each on the 0.5 s grid of ``load_log``; each record split 75/25 % into
  set 1 / set 2 (``identify --validation-data``).
* Validation: the MARIN zig-zag 10/10 and 35 deg turning circle, another basin and another model,
  given in full-scale values: brought to model scale by Froude scaling with the files' scale
  factor 45.7 (time / sqrt(45.7), u, v / sqrt(45.7), r (deg/s) x sqrt(45.7), delta unchanged),
  body velocities from the earth-frame dx0, dy0 rotated by psi, time = row index x 0.1353 s
  (the file prints time with 3 digits), then the same ``load_log`` onto the 0.5 s grid.
* Everything else as above (``identify_log`` default, ARX with the CV-chosen orders, SysIdentPy);
  the validation records are scored only. Run once with main's code, once with the branch's.

Two diagnostic rows: what the data can decide (protocols fixed 2026-12-17 before their first run)
------------------------------------------------------------------------------------------------
Fixed by the lead's task (2026-12-17, 01:30 UTC) and committed here (01:32 UTC) before either row ran.
Beside the goal table, never instead of it (the goal rows keep the splits above). Each is run once, blind.
Everything not said here is as above (``identify_log`` default, ARX with the CV-chosen orders, SysIdentPy as
``bench_log`` runs it, the same k0 and score).

``--only kvlcc2-multi`` (JSON ``kvlcc2_multi``): the basin's other zig-zags added to the estimation.
* Estimation (multi-experiment, three records, never joined; loaded as the blind check loads HSVA):
  HSVA 10/10 P whole, HSVA 35/05 whole, and HSVA 20/10 P's first 80 % (the ``kvlcc2`` row's sets 1 + 2,
  ``split_log(log, (0.6, 0.2, 0.2))``'s set 1 + set 2, as one contiguous slice); each record split 75/25 %
  into set 1 / set 2 (``identify_log(est, validation=[val])``).
* Validation: HSVA 20/10 P's last 20 %, the ``kvlcc2`` row's validation samples exactly (asserted: the same
  length and first time stamp as that row's validation record).
* Question: with more experiments of the same basin, does the default reach <= 0.9 x ARX on u, v, r of the
  same validation samples? (The ``kvlcc2`` row's numbers beside it: run ``--only kvlcc2,kvlcc2-multi``.)

``--only coverage`` (JSON ``coverage_glider``, ``coverage_kvlcc2``): single records, the validation block
chosen by input coverage (``metrics.coverage_block``; it reads the inputs only, no output).
* The record (glider dive; KVLCC2 20/10 P, loaded as their rows load them) cut into five contiguous blocks
  of equal length (the last takes the rest). For each block, the number of its samples with any input
  outside the range of the other four blocks' inputs, widened as ``free_run_within_estimation_range``
  widens it (``metrics._estimation_range`` with ``INPUT_RANGE_MARGIN``). The block with the fewest such
  samples is chosen; ties -> the latest block.
* Validation = that block; estimation = the remaining blocks as contiguous records (one or two, never
  joined across the gap), each split 75/25 % into set 1 / set 2 (``identify_log(est, validation=[block])``).
  If the rule chooses block 5 (the issue's split), the row differs from the issue's only by the 75/25 split
  of the estimation; it is reported all the same.
* Question: when the validation lies in the estimation's regime, is the HNFN <= 0.9 x ARX on the glider's
  w, pitch and KVLCC2's u, v, r? Reported: per output HNFN / ARX / SysIdentPy, the ratios, the chosen
  block, every block's excursion count, the HNFN's ``free_run_within_estimation_range``.

Both rows run only when named in ``--only`` (a run without ``--only`` is the goal table alone). Note added after
the run (no change to the protocol): five equal blocks need not end where the 60/20/20 split does. On KVLCC2 20/10 P
(381 samples) block 5 starts at sample 304 and the issue's validation at 305, so that row also has one more
validation sample.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = os.environ.get("HNFN_AUV_DATA")
PEERS_PY = Path(os.environ.get("HNFN_AUV_PEERS_PYTHON", str(ROOT / ".venv-peers" / "bin" / "python")))

PEER_SCRIPT = r"""
import json, sys, time
import numpy as np
from sysidentpy.model_structure_selection import FROLS
from sysidentpy.basis_function import Polynomial
from sysidentpy.parameter_estimation import LeastSquares
d = np.load(sys.argv[1])
U1, Y1, Uv, Yv = d["U1"], d["Y1"], d["Uv"], d["Yv"]
lag = int(d["lag"])
from sysidentpy.utils.display_results import results
out = {"pred": [], "fit_s": 0.0, "version": __import__("sysidentpy").__version__}
preds, terms = [], []
for i in range(Y1.shape[1]):
    t0 = time.perf_counter()
    m = FROLS(ylag=lag, xlag=[list(range(1, lag + 1))] * U1.shape[1] if U1.shape[1] > 1 else lag,
              basis_function=Polynomial(degree=2), order_selection=True, info_criteria="aic", n_info_values=15,
              estimator=LeastSquares())
    m.fit(X=U1, y=Y1[:, i:i + 1])
    out["fit_s"] += time.perf_counter() - t0
    terms.append([[str(a), float(b)] for a, b, _ in results(m.final_model, m.theta, m.err, m.n_terms, err_precision=8, dtype="sci")])
    p = m.predict(X=Uv, y=Yv[:lag, i:i + 1])
    preds.append(np.asarray(p, dtype=float).ravel()[: Yv.shape[0]])
np.save(sys.argv[2], np.column_stack(preds))
print(json.dumps({"fit_s": out["fit_s"], "version": out["version"], "terms": terms}))
"""


def _fill(a: np.ndarray) -> np.ndarray:
    """Linear interpolation over missing samples (the peer cannot take NaN)."""
    a = a.copy()
    for j in range(a.shape[1]):
        col = a[:, j]
        ok = np.isfinite(col)
        if not ok.all():
            col[~ok] = np.interp(np.flatnonzero(~ok), np.flatnonzero(ok), col[ok])
    return a


def run_peer(U1, Y1, Uv, Yv, lag=2):
    if not PEERS_PY.exists():
        return None, {"error": f"{PEERS_PY} not found"}
    with tempfile.TemporaryDirectory() as tmp:
        inp = Path(tmp) / "in.npz"
        outp = Path(tmp) / "out.npy"
        np.savez(inp, U1=_fill(U1), Y1=_fill(Y1), Uv=_fill(Uv), Yv=_fill(Yv), lag=lag)
        r = subprocess.run([str(PEERS_PY), "-c", PEER_SCRIPT, str(inp), str(outp)], capture_output=True, text=True, timeout=1800)
        if r.returncode != 0:
            return None, {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
        info = json.loads(r.stdout.strip().splitlines()[-1])
        return np.load(outp), info


def rmse_cols(Y, P, names, scale=None, k0=0):
    from hnfn_auv.ident.metrics import rmse

    scale = scale or {}
    return {n: rmse(Y[k0:, i] * scale.get(n, 1.0), P[k0:, i] * scale.get(n, 1.0)) for i, n in enumerate(names)}


def _mean_error(Y, P, names):
    """Per output the free run's mean error (prediction − measurement) over the scored samples: a level
    error when its square is most of the RMSE's square, a spread when it is small."""
    return {n: float(np.nanmean(P[:, i] - Y[:, i])) for i, n in enumerate(names)}


def bench_auv(say):
    from hnfn_auv.ident.arx import ARXModel
    from hnfn_auv.ident.auv import arx_baseline, aux_of, fit_auv_identifier, simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.ident.metrics import NU_NAMES
    from hnfn_auv.vehicle import load_vehicle

    veh = load_vehicle("unsw-canberra")
    recs = {k: simulate_auv_record(veh, tau, 0.1, seed=i + 1) for i, (k, (t, tau)) in enumerate(paper_excitation(0).items())}
    r1, r2, rv = recs["set1"], recs["set2"], recs["validation"]
    deg = {n: 180 / np.pi for n in ("p", "q", "r")}
    k0 = 4
    out, models = {}, {}
    for iset in ("paper", "paper-regressors", "extended"):
        say(f"AUV: HNFN {iset} set")
        t0 = time.perf_counter()
        m = models[iset] = fit_auv_identifier(iset, r1, r2, physics=PHYSICS)
        fit_s = time.perf_counter() - t0
        P = m.predict(rv.tau, rv.nu_meas, aux_of(m, rv), "free_run", n_initial=k0)
        out[f"HNFN ({iset} set)"] = {"rmse": rmse_cols(rv.nu, P, NU_NAMES, deg, k0), "fit_s": fit_s,
                                     "structure": {"lags": m.max_lag + 1, "aux": list(m.aux), "residual": dict(m.selected_),
                                                   "chosen": getattr(m, "selection_", {}).get("chosen"),
                                                   "arx_reference": getattr(m, "arx_reference_", {})}}
    # the baseline: ARX(n, n) with n chosen by the paper set's own selection (blocked CV, 1-SE), fitted
    # on the same estimation records; beside it the ARX whose orders data set 2 alone chooses
    say("AUV: ARX")
    t0 = time.perf_counter()
    arx = arx_baseline(models["paper"], r1, r2)
    fit_s = time.perf_counter() - t0
    P = arx.simulate(rv.nu_meas, rv.tau, "free_run", n_initial=k0)
    out["ARX"] = {"rmse": rmse_cols(rv.nu, P, NU_NAMES, deg, k0), "fit_s": fit_s, "orders": [arx.na, arx.nb]}
    t0 = time.perf_counter()
    arx2 = ARXModel.select(r1.nu_meas, r1.tau, r2.nu_meas, r2.tau)
    fit_s = time.perf_counter() - t0
    P = arx2.simulate(rv.nu_meas, rv.tau, "free_run", n_initial=k0)
    out["ARX (set-2 orders)"] = {"rmse": rmse_cols(rv.nu, P, NU_NAMES, deg, k0), "fit_s": fit_s, "orders": [arx2.na, arx2.nb]}
    say("AUV: SysIdentPy NARX")
    P, info = run_peer(np.vstack([r1.tau, r2.tau]), np.vstack([r1.nu_meas, r2.nu_meas]), rv.tau, rv.nu_meas)
    out["SysIdentPy"] = {"rmse": rmse_cols(rv.nu, P, NU_NAMES, deg, k0) if P is not None else None, "fit_s": info.get("fit_s"),
                         "error": info.get("error"), "version": info.get("version")}
    return {"channels": list(NU_NAMES), "units": "u, v, w m/s; p, q, r deg/s", "models": out}


def bench_log(name, log, say, validation=None):
    from hnfn_auv.ident.from_logs import identify_log

    say(f"{name}: HNFN + ARX")
    t0 = time.perf_counter()
    res = identify_log(log, validation=validation, physics=PHYSICS)
    total = time.perf_counter() - t0
    from hnfn_auv.ident.arx import ARXModel
    from hnfn_auv.ident.identifier import LAG_RANGE

    names = list(res.log.output_names)
    PV = res.sets["validation"]
    # every model starts from the same measured first k0 samples and is scored after them
    k0 = max(max(LAG_RANGE), res.model.max_lag + 1, res.arx.na)
    Yv = np.vstack([p.Y[k0:] for p in PV])
    st = res.metrics["hnfn_structure"]
    # the earlier baseline: orders chosen on data set 2 alone (ARXModel.select), fitted on set 1
    arx2 = ARXModel.select([p.Y for p in res.sets["set1"]], [p.U for p in res.sets["set1"]],
                           [p.Y for p in res.sets["set2"]], [p.U for p in res.sets["set2"]])
    free = lambda f: np.vstack([f(p)[k0:] for p in PV])  # noqa: E731
    PH = free(lambda p: res.model.predict(p.U, p.Y, None, "free_run", n_initial=k0))
    PA = free(lambda p: res.arx.simulate(p.Y, p.U, "free_run", n_initial=k0))
    out = {
        "HNFN": {"rmse": rmse_cols(Yv, PH, names), "mean_error": _mean_error(Yv, PH, names),
                 "fit_s": res.timing_s["hnfn_fit"], "structure": {"lags": st["lags"], "residual": st["residual_candidate"],
                                                                  "chosen": st.get("selection", {}).get("chosen"),
                                                                  "simulation_training": st["simulation_training"]}},
        "ARX": {"rmse": rmse_cols(Yv, PA, names), "mean_error": _mean_error(Yv, PA, names),
                "fit_s": res.timing_s["arx_fit"], "orders": [res.arx.na, res.arx.nb]},
        "ARX (set-2 orders)": {"rmse": rmse_cols(Yv, free(lambda p: arx2.simulate(p.Y, p.U, "free_run", n_initial=k0)), names),
                               "fit_s": None, "orders": [arx2.na, arx2.nb]},
    }
    out["HNFN"]["cv_best_products"] = _best_product_candidate(st)
    out["HNFN"]["cv_vetoed"] = st.get("selection", {}).get("vetoed")  # what the admissibility refused, and where
    if len(PV) > 1:  # several validation records: each one's free run as well
        for key, f in (("HNFN", lambda p: res.model.predict(p.U, p.Y, None, "free_run", n_initial=k0)),
                       ("ARX", lambda p: res.arx.simulate(p.Y, p.U, "free_run", n_initial=k0))):
            out[key]["rmse_per_record"] = {p.source: rmse_cols(p.Y[k0:], f(p)[k0:], names) for p in PV}
    say(f"{name}: SysIdentPy NARX")
    est = res.sets["set1"] + res.sets["set2"]
    preds, info = [], {}
    for p in PV:
        P, info = run_peer(np.vstack([q.U for q in est]), np.vstack([q.Y for q in est]), p.U, p.Y)
        preds.append(P)
    ok = all(P is not None for P in preds)
    out["SysIdentPy"] = {"rmse": rmse_cols(Yv, np.vstack([P[k0:] for P in preds]), names) if ok else None,
                         "fit_s": info.get("fit_s"), "error": info.get("error"), "version": info.get("version"),
                         # each output's final model: [term, coefficient] (SysIdentPy's names: y = that output, x1.. = the inputs)
                         "terms": dict(zip(names, info["terms"])) if info.get("terms") else None}
    return {"channels": names, "units": {n: res.log.units.get(n, "as in the file") for n in names}, "models": out,
            "validation_std": res.metrics["validation_std"], "warnings": res.metrics["diagnostics"]["warnings"],
            "excursions_free_run": res.metrics["diagnostics"]["excursions"]["free_run"], "total_s": total,
            "free_run_within_estimation_range": res.metrics["free_run_within_estimation_range"]}


KVLCC2_SCALE = 45.7  # the SIMMAN 2008 KVLCC2 models' scale factor (ship_data_kvlcc2_model.yml)
MARIN_DT = 0.1353    # s, full scale: the MARIN files' sample time (their time column has 3 digits)


KVLCC2_UNITS = {"u": "m/s", "v": "m/s", "r": "deg/s"}


def _hsva(D: Path, z: str):
    """An HSVA KVLCC2 zig-zag (``z`` e.g. "20_10_P"): rudder delta (deg) -> u, v (m/s), r (deg/s) on the 0.5 s grid."""
    from hnfn_auv.ident.logs import load_log

    names = "time,x0,y0,psi,u,v,r,p,delta,rev,thrust,torque".split(",")
    return load_log(D / "kvlcc2_simman2008_free_running" / "hsva" / f"HSVA_CPMC_KVLCC2_Z_{z}.dat", "delta", "u,v,r", time="time",
                    sep="whitespace", skip_rows=4, names=names, dt=0.5, units=KVLCC2_UNITS)


def _glider(D: Path):
    """The Slocum glider dive: batt_pos, pump_vol, mot_pwr -> w (outside ±3 m/s missing), pitch."""
    from hnfn_auv.ident.logs import load_log

    return load_log(D / "slocum_glider_kolumbo_2019/glider_data.csv", "batt_pos,pump_vol,mot_pwr", "w,pitch", time="time",
                    limits={"w": (-3.0, 3.0)}, units={"w": "m/s", "pitch": "deg"})


def _piece(lg, a: int, b: int):
    """Samples [a, b) of a record, named so (a slice keeps the file's name otherwise)."""
    from dataclasses import replace

    return replace(lg.slice(a, b), source=f"{lg.source} [{a}:{b}]")


def bench_kvlcc2_multi(D: Path, say):
    """Row ``kvlcc2-multi`` (module docstring): HSVA 10/10 P, 35/05 and 20/10 P's first 80 % -> 20/10 P's last 20 %."""
    from hnfn_auv.ident.from_logs import split_experiments

    kv = _hsva(D, "20_10_P")
    issue = split_experiments([kv], [], (0.6, 0.2, 0.2))  # the kvlcc2 row's split, as identify_log makes it
    n_est = issue["set1"][0].n + issue["set2"][0].n
    val, ref = _piece(kv, n_est, kv.n), issue["validation"][0]
    if val.n != ref.n or val.t[0] != ref.t[0] or not np.array_equal(val.U, ref.U, equal_nan=True):
        raise AssertionError(f"kvlcc2-multi: validation {val.n} samples from t = {val.t[0]} is not the kvlcc2 row's "
                             f"({ref.n} from t = {ref.t[0]})")
    est = [_hsva(D, "10_10_P"), _hsva(D, "35_05"), _piece(kv, 0, n_est)]
    out = bench_log("KVLCC2 multi (HSVA 10/10, 35/05, 20/10 first 80 % -> 20/10 last 20 %)", est, say, validation=[val])
    out["records"] = {"estimation": [{"source": lg.source, "n": lg.n} for lg in est],
                      "validation": {"source": val.source, "n": val.n, "t0": float(val.t[0])}}
    return out


def bench_coverage(name: str, log, say):
    """Row ``coverage`` (module docstring): validation = the block ``metrics.coverage_block`` chooses."""
    from hnfn_auv.ident.metrics import coverage_block

    cb = coverage_block(log.U, 5)
    a, b = cb.edges[cb.block]
    val = _piece(log, a, b)
    est = [_piece(log, s, e) for s, e in ((0, a), (b, log.n)) if e > s]  # one or two records, never joined
    say(f"{name} coverage: block {cb.block + 1} of 5 (excursions per block {cb.excursions})")
    out = bench_log(f"{name} coverage (validation = block {cb.block + 1})", est, say, validation=[val])
    out["coverage"] = {"chosen_block": cb.block + 1, "issue_split": cb.block == len(cb.edges) - 1,
                       "blocks": [{"block": i + 1, "samples": [s, e], "t": [float(log.t[s]), float(log.t[e - 1])], "excursions": c}
                                  for i, ((s, e), c) in enumerate(zip(cb.edges, cb.excursions))],
                       "estimation": [{"source": lg.source, "n": lg.n} for lg in est]}
    return out


def bench_kvlcc2_blind(D: Path, say):
    """The blind multi-record check (module docstring): HSVA records -> MARIN records."""
    import pandas as pd

    from hnfn_auv.ident.logs import load_log

    kv = D / "kvlcc2_simman2008_free_running"
    units = KVLCC2_UNITS
    est = [_hsva(D, z) for z in ("10_10_P", "20_10_P", "35_05")]
    s = float(np.sqrt(KVLCC2_SCALE))
    val = []
    with tempfile.TemporaryDirectory() as tmp:
        for rec in ("zz_10", "tc_35"):
            a = np.loadtxt(kv / "marin" / f"MARIN_FREE_KVLCC2_{rec}_m.dat", skiprows=3)
            psi = np.radians(a[:, 4])
            u = a[:, 5] * np.cos(psi) + a[:, 6] * np.sin(psi)
            v = -a[:, 5] * np.sin(psi) + a[:, 6] * np.cos(psi)
            csv = Path(tmp) / f"marin_{rec}.csv"
            pd.DataFrame({"time": np.arange(len(a)) * MARIN_DT / s, "u": u / s, "v": v / s, "r": a[:, 8] * s,
                          "delta": a[:, 9]}).to_csv(csv, index=False)
            val.append(load_log(csv, "delta", "u,v,r", time="time", dt=0.5, units=units))
    out = bench_log("KVLCC2 blind (HSVA -> MARIN)", est, say, validation=val)
    out["records"] = {"estimation": [lg.source for lg in est], "validation": ["MARIN zz_10 (model scale)", "MARIN tc_35 (model scale)"]}
    return out


def _best_product_candidate(st) -> dict | None:
    """The product-backbone candidate with the lowest CV score (``hnfn_structure.tried``): whether
    the every-fold rule admitted it and its held-block errors / the ARX reference's, per fold and
    output (how often and by how much it loses where it is blocked)."""
    tried, ref = st.get("tried", {}), st.get("arx_reference", {})
    arx = tried.get(f"lag {ref.get('lag')} [" + ",".join(["none"] * len(st.get("residual_candidate", {}))) + "]")
    prods = {k: v for k, v in tried.items() if " products [" in k and isinstance(v, dict)}
    if not prods or arx is None:
        return None
    k = min(prods, key=lambda k: prods[k]["cv_score"])
    ratio = (np.array(prods[k]["fold_nrmse"]) / np.array(arx["fold_nrmse"])).tolist()
    return {"candidate": k, "cv_score": prods[k]["cv_score"], "cv_score_arx": arx["cv_score"], "admissible": prods[k]["admissible"],
            "fold_ratio_to_arx": ratio}


def _veto_lines(ve) -> list[str]:
    """The selection's refusals (``selection.vetoed``) as Markdown list lines: per output the best
    candidate changing that sub-model alone that beat the chosen CV score and was refused, where."""
    if not ve:
        return []
    out = []
    for name, v in [("any", ve.get("best"))] + list(ve.get("per_output", {}).items()):
        if v is None:
            out.append(f"- refused ({name}): none with a lower CV score than the chosen candidate")
            continue
        why = "diverged" if v.get("diverged") else f"{v['ratio_to_arx']:.3f} x ARX"
        folds = ", ".join("diverged" if r is None else f"{r:.3f}" for r in v["fold_max_ratio"])
        out.append(f"- refused ({name}): {v['candidate']} (CV {v['cv_score']:.4f}): fold {v['fold']} output {v['output']} "
                   f"{why}; worst ratio per fold {folds}")
    return out


def _logdata(name, U, Y, dt, inputs, outputs, t0=0.0):
    from hnfn_auv.ident.logs import LogData

    U = np.asarray(U, dtype=float).reshape(len(U), -1)
    Y = np.asarray(Y, dtype=float).reshape(len(Y), -1)
    return LogData(source=name, t=t0 + np.arange(len(U)) * dt, dt=dt, input_names=tuple(inputs), output_names=tuple(outputs),
                   U=np.ascontiguousarray(U), Y=np.ascontiguousarray(Y))


def bench_speed_identify(say, tmp: Path):
    """``hnfn-auv identify`` on a synthetic 10 000 x (4 in, 3 out) log: CLI wall time."""
    rng = np.random.default_rng(0)
    n = 10_000
    U = np.column_stack([np.repeat(rng.uniform(-1, 1, n // 20 + 1), 20)[:n] for _ in range(4)])
    Y = np.zeros((n, 3))
    for k in range(1, n - 1):
        Y[k + 1, 0] = 0.8 * Y[k, 0] + 0.1 * np.tanh(2 * U[k, 0]) + 0.05 * U[k, 1] * U[k, 2]
        Y[k + 1, 1] = 0.9 * Y[k, 1] - 0.05 * Y[k, 0] ** 2 + 0.1 * U[k, 2]
        Y[k + 1, 2] = 0.7 * Y[k, 2] + 0.2 * Y[k - 1, 1] + 0.1 * U[k, 3]
    Y += 0.001 * rng.standard_normal(Y.shape)
    import pandas as pd

    csv = tmp / "speed_log.csv"
    pd.DataFrame({"time": np.arange(n) * 0.1, **{f"u{j}": U[:, j] for j in range(4)},
                  **{f"y{i}": Y[:, i] for i in range(3)}}).to_csv(csv, index=False)
    # the command line of the package this interpreter imports (the baseline's with --baseline-src)
    def identify(data, out):
        return subprocess.run([sys.executable, "-m", "hnfn_auv.cli", "identify", "--data", str(data), "--time", "time", "--inputs", "u0,u1,u2,u3",
                               "--outputs", "y0,y1,y2", "--out", str(out), "--force"], capture_output=True, text=True, timeout=1800)

    # untimed warm-up on the first 1000 samples: numba's cache filled (the baseline's is a fresh
    # folder), so that both packages are timed warm, as a user's second run [choice, 2026-12-17: the
    # baseline was timed with its compilation, about 20 s, and the branch warm]
    say("speed: warm-up (numba cache) on 1000 x 4 in x 3 out")
    warm = tmp / "speed_warm.csv"
    pd.read_csv(csv).iloc[:1000].to_csv(warm, index=False)
    t0 = time.perf_counter()
    rw = identify(warm, tmp / "speed_warm_out")
    warm_s = time.perf_counter() - t0
    say("speed: hnfn-auv identify on 10 000 x 4 in x 3 out")
    import resource

    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = identify(csv, tmp / "speed_out")
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # CPU time of the identify process (user + system, both cores): less sensitive to a shared machine's load than the wall time
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    doc = json.loads((tmp / "speed_out" / "metrics.json").read_text()) if r.returncode == 0 else {}
    return {"identify_cli_s": wall, "identify_cpu_s": cpu, "warmup_s": warm_s, "warmup_returncode": rw.returncode,
            "returncode": r.returncode, "error": r.stderr.strip()[-300:] if r.returncode else None,
            "hnfn_fit_s": doc.get("timing_s", {}).get("hnfn_fit"),
            "free_run_ratio_hnfn_to_arx": doc.get("metrics", {}).get("free_run_ratio_hnfn_to_arx")}


REPEATS = 7
PHYSICS = False  # --physics: the HNFN family also offers backbones with the product regressors


def _best(fn, repeats):
    """Best wall time of ``repeats`` runs: the machine is shared, the minimum is the cost."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_speed(say):
    from hnfn_auv.ident.auv import auv_identifier, aux_of, simulate_auv_record
    from hnfn_auv.ident.excitation import paper_excitation
    from hnfn_auv.vehicle import load_vehicle

    say("speed: on-line step")
    veh = load_vehicle("unsw-canberra")
    ex = paper_excitation(0)
    recs = {k: simulate_auv_record(veh, tau, 0.1, seed=i + 1) for i, (k, (t, tau)) in enumerate(ex.items())}
    r1, r2, rv = recs["set1"], recs["set2"], recs["validation"]
    out = {}
    import inspect

    has_products = "physics" in inspect.signature(auv_identifier).parameters
    for iset in ("paper", "paper-hnfn-only", "extended") + (("extended+products",) if has_products else ()):
        # extended+products: the regressors of the opt-in family with products (fit_auv_identifier(physics=True));
        # paper: the default paper-set family (the paper's premises on the ARX regressors); paper-hnfn-only: the
        # paper's HNFN alone on its regressors (what "paper" measured before 2026-12-16, 09 UTC)
        kw = {"physics": True} if iset == "extended+products" else {}
        m = auv_identifier(iset.split("+")[0].replace("-hnfn-only", ""), hnfn={"epochs": 5, "de": None}, candidates=False,
                           backbone=(iset != "paper-hnfn-only"), lags=2, **kw)
        m.fit(r1.tau, r1.nu_meas, aux_of(m, r1))
        A = aux_of(m, rv)
        oid = m.online()
        oid.reset(rv.nu_meas[0], a0=A[0] if A.shape[1] else None)
        oid.step(rv.tau[0], rv.nu_meas[0], a_meas=A[0] if A.shape[1] else None)  # warm-up
        n = rv.t.size

        def steps():
            for k in range(n):
                oid.step(rv.tau[k], rv.nu_meas[k], a_meas=A[k] if A.shape[1] else None)

        per_step = _best(steps, REPEATS) / n
        # the compiled loop alone (what a compiled closed loop pays per sample)
        loop = _best(lambda: m.run_online(rv.tau, rv.nu_meas, A, "one_step"), REPEATS) / n
        # naive baseline: six HNFNRegressor calls per step (partial_fit + predict) in Python
        regs = [m.regression_data(j, rv.tau, rv.nu_meas, A) for j in range(6)]
        nh = getattr(m, "n_hnfn_", [r[0].shape[1] for r in regs])  # the HNFN's inputs (products feed the backbone only)
        regs = [(X[:, :n], y) for (X, y), n in zip(regs, nh)]
        n_b = 100

        def naive_steps():
            for k in range(n_b):
                for j, sub in enumerate(m.models_):
                    X, y = regs[j]
                    sub.partial_fit(X[k:k + 1], y[k:k + 1])
                    sub.predict(X[k + 1:k + 2])

        naive = _best(naive_steps, 3) / n_b
        out[iset] = {"online_step_us": per_step * 1e6, "compiled_loop_us_per_sample": loop * 1e6,
                     "naive_six_regressors_us": naive * 1e6}
    return out


def bench_paper(say):
    from hnfn_auv.ident.experiments import identify_paper

    say("identify_paper() (warm numba cache)")
    t0 = time.perf_counter()
    identify_paper(quick=False)
    return {"identify_paper_s": time.perf_counter() - t0}


def _md_table(block):
    ch = block["channels"]
    lines = ["| model | " + " | ".join(ch) + " | fit (s) |", "|---|" + "---|" * (len(ch) + 1)]
    for name, row in block["models"].items():
        r = row.get("rmse")
        cells = [f"{r[c]:.4g}" if r and np.isfinite(r[c]) else "diverged/—" for c in ch]
        fit = row.get("fit_s")
        lines.append(f"| {name} | " + " | ".join(cells) + (f" | {fit:.2f} |" if fit is not None else " | — |"))
    h = [k for k in block["models"] if k.startswith("HNFN") or k == "ARX (set-2 orders)"]
    a = block["models"]["ARX"]["rmse"]
    for k in h:
        r = block["models"][k]["rmse"]
        lines.append(f"| {k} / ARX | " + " | ".join(f"{r[c] / a[c]:.3f}" for c in ch) + " | |")
    return "\n".join(lines)


def main(argv=None):
    from rich.console import Console

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import hnfn_accuracy as acc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, default=Path(DATA_DIR) if DATA_DIR else None,
                    help="folder with the public data sets (default: $HNFN_AUV_DATA)")
    ap.add_argument("--skip-paper", action="store_true", help="do not time the whole identify_paper() run")
    ap.add_argument("--skip-speed", action="store_true", help="skip the speed measurements")
    ap.add_argument("--only", help="comma-separated subset of: auv,glider,kvlcc2,kvlcc2-blind,tanks,silverbox,np1,np2,np3,np4; "
                    "the diagnostic rows kvlcc2-multi, coverage (only when named here)")
    ap.add_argument("--json", type=Path, help="write the raw numbers here")
    ap.add_argument("--baseline-src", type=Path, help="also time the speed part with the package in this source tree "
                    "(e.g. an export of main: git archive main | tar -x -C DIR), in the same run")
    ap.add_argument("--speed-json", type=Path, help=argparse.SUPPRESS)  # internal: speed part only, numbers to this file
    ap.add_argument("--physics", action="store_true", help="HNFN with the product regressors (identify --physics)")
    args = ap.parse_args(argv)
    global PHYSICS
    PHYSICS = args.physics
    if args.speed_json:
        say = lambda m: print(m, file=sys.stderr)  # noqa: E731
        with tempfile.TemporaryDirectory() as tmp:
            out = {"speed_identify": bench_speed_identify(say, Path(tmp)), "speed": bench_speed(say)}
        if not args.skip_paper:
            out["speed"].update(bench_paper(say))
        args.speed_json.write_text(json.dumps(out))
        return
    if args.data_dir is None or not args.data_dir.is_dir():
        ap.error("give --data-dir (or set HNFN_AUV_DATA) to the folder with the public data sets")
    D = args.data_dir
    acc.DATA_DIR = D
    console = Console(stderr=True)
    say = lambda m: console.print(f"[dim]{m}[/]")  # noqa: E731
    only = set(args.only.split(",")) if args.only else None
    want = lambda k: only is None or k in only  # noqa: E731
    named = lambda k: only is not None and k in only  # noqa: E731  (the diagnostic rows run only when asked for)
    results = {"date": time.strftime("%Y-%m-%d"), "machine": f"{os.cpu_count()} cores, Python {sys.version.split()[0]}"}
    t_start = time.perf_counter()
    if want("auv"):
        results["auv"] = bench_auv(say)
    if want("glider"):
        results["glider"] = bench_log("glider", _glider(D), say)
    if want("kvlcc2"):
        results["kvlcc2"] = bench_log("KVLCC2", _hsva(D, "20_10_P"), say)
    if want("kvlcc2-blind"):
        results["kvlcc2_blind"] = bench_kvlcc2_blind(D, say)
    if named("kvlcc2-multi"):  # the diagnostic rows (module docstring), beside the goal table
        results["kvlcc2_multi"] = bench_kvlcc2_multi(D, say)
    if named("coverage"):
        results["coverage_glider"] = bench_coverage("glider", _glider(D), say)
        results["coverage_kvlcc2"] = bench_coverage("KVLCC2", _hsva(D, "20_10_P"), say)
    if want("tanks"):
        c = acc.tanks_case()
        results["tanks"] = bench_log("Cascaded Tanks", _logdata("tanks_estimation", c["u1"], c["y1"], 4.0, ["u"], ["y"]), say,
                                     validation=_logdata("tanks_validation", c["ut"], c["yt"], 4.0, ["u"], ["y"]))
    if want("silverbox"):
        import pandas as pd

        sb = pd.read_csv(D / "silverbox" / "SNLS80mV.csv")
        u, y = sb["V1"].to_numpy(float), sb["V2"].to_numpy(float) * 1e3  # mV
        dt = 2**14 / 1e7
        results["silverbox"] = bench_log("Silverbox", _logdata("silverbox_estimation", u[40650:90650], y[40650:90650], dt, ["V1"],
                                                                ["V2_mV"]), say,
                                         validation=_logdata("silverbox_arrow", u[:40000], y[:40000], dt, ["V1"], ["V2_mV"]))
    for k in ("np1", "np2", "np3", "np4"):
        if want(k):
            c = acc.np_case(k)
            est = [_logdata(f"{k}_set_a", c["u1"], c["y1"], 1.0, ["u"], ["y"]),
                   _logdata(f"{k}_set_b", c["u2"], c["y2"], 1.0, ["u"], ["y"])]
            results[k] = bench_log(k, est, say, validation=_logdata(f"{k}_test", c["ut"], c["yt"], 1.0, ["u"], ["y"]))
    results["accuracy_wall_s"] = time.perf_counter() - t_start
    if not args.skip_speed:
        with tempfile.TemporaryDirectory() as tmp:
            results["speed_identify"] = bench_speed_identify(say, Path(tmp))
        results["speed"] = bench_speed(say)
        if not args.skip_paper:
            results["speed"].update(bench_paper(say))
        if args.baseline_src:
            say(f"speed: baseline package from {args.baseline_src}")
            with tempfile.TemporaryDirectory() as tmp:
                env = {**os.environ, "PYTHONPATH": str(args.baseline_src / "src"), "NUMBA_CACHE_DIR": tmp}
                cmd = [sys.executable, str(Path(__file__).resolve()), "--speed-json", str(Path(tmp) / "b.json"),
                       "--data-dir", str(D)] + (["--skip-paper"] if args.skip_paper else [])
                r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
                results["baseline_speed"] = (json.loads((Path(tmp) / "b.json").read_text()) if r.returncode == 0
                                             else {"error": r.stderr.strip()[-500:]})
    if args.json:
        from hnfn_auv.io import write_json

        write_json(args.json, results)
    print(f"Run {results['date']}, {results['machine']}.\n")
    for key in [k for k in ("auv", "glider", "kvlcc2", "kvlcc2_blind", "tanks", "silverbox", "np1", "np2", "np3", "np4",
                            "kvlcc2_multi", "coverage_glider", "coverage_kvlcc2") if k in results]:
        print(f"**{key}** ({results[key]['units']}), validation, free-run RMSE\n")
        print(_md_table(results[key]) + "\n")
        cov = results[key].get("coverage")
        if cov:
            print(f"- validation = block {cov['chosen_block']} of 5" + (" (the issue's split's block)" if cov["issue_split"] else "")
                  + "; samples outside the other blocks' input range, per block: "
                  + ", ".join(f"{b['block']}: {b['excursions']}" for b in cov["blocks"]))
        if key == "kvlcc2_multi" and "kvlcc2" in results:  # the issue row's numbers on the same validation samples
            h, a = results["kvlcc2"]["models"]["HNFN"]["rmse"], results["kvlcc2"]["models"]["ARX"]["rmse"]
            print("- the kvlcc2 row (same validation samples, this run): HNFN / ARX "
                  + ", ".join(f"{c} {h[c] / a[c]:.3f}" for c in results[key]["channels"]))
        for w in results[key].get("warnings", []):
            print(f"- warning: {w}")
        wr = results[key].get("free_run_within_estimation_range")
        if wr and wr["samples"] < wr["of"] and wr["ratio_hnfn_to_arx"]:  # the part before the first input excursion
            print(f"- before the first input excursion ({wr['samples']} of {wr['of']} samples): HNFN / ARX "
                  + ", ".join(f"{c} {r:.3f}" for c, r in wr["ratio_hnfn_to_arx"].items() if r is not None))
        for line in _veto_lines(results[key]["models"].get("HNFN", {}).get("cv_vetoed")):
            print(line)
        print()
    if "speed_identify" in results:
        print(f"hnfn-auv identify, 10 000 x 4 in x 3 out: {results['speed_identify']}")
    if "speed" in results:
        print("| input set | OnlineIdentifier.step (µs) | compiled loop (µs/sample) | naive (µs) |")
        print("|---|---|---|---|")
        for iset, s in results["speed"].items():
            if isinstance(s, dict):
                print(f"| {iset} | {s['online_step_us']:.1f} | {s['compiled_loop_us_per_sample']:.2f} | {s['naive_six_regressors_us']:.0f} |")
        if "identify_paper_s" in results["speed"]:
            print(f"\nWhole identify_paper() run: {results['speed']['identify_paper_s']:.1f} s")
    if "baseline_speed" in results:
        print(f"\nbaseline ({args.baseline_src}), same run: {json.dumps(results['baseline_speed'])}")


if __name__ == "__main__":
    main()
