"""Identification of a user's vehicle from logged data (the paper's §4.4–4.5; ``hnfn-auv identify``).

One MISO sub-model per logged output, all running together SSPM-fed like the AUV's six. Default
family (``backbone_identifier``): the regressors of ARX(n, n) (every input and output at lags
0..n−1), a linear backbone fitted by least squares (it *is* ARX(n, n)) plus an HNFN on its
residual; lags, residual candidate and simulation-error training all chosen by blocked
cross-validation over the estimation record (``crossval.select_cv``), never on validation. The
linear ARX baseline has its orders (1..4) chosen by the same cross-validation and is fitted on
the same records as the HNFN's final fit, so both are compared in free run on data neither has
seen, from the same measured start.
Several experiments (logs) may be given; each is split and simulated on its own.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from hnfn_auv.ident.arx import ARXModel
from hnfn_auv.ident.auv import BACKBONE_X_CLIP, BACKBONE_Y_CLIP, DEFAULT_HNFN, HNFN_CANDIDATES
from hnfn_auv.ident.identifier import (LAG_RANGE, RESIDUAL_CANDIDATES, CoupledIdentifier, SubModelSpec, lagged_regressors, physics_terms,
                                       select_lags)
from hnfn_auv.ident.crossval import reference_arx, select_cv
from hnfn_auv.ident.frols import product_pool
from hnfn_auv.ident.kernels import RF_OFFSET, RF_SCALE
from hnfn_auv.ident.logs import LogData, LogError, split_log
from hnfn_auv.ident.metrics import (MODES, excitation_warnings, excursions, first_input_excursion, input_range_excursions,
                                    residual_correlations, rmse_per_channel, stuck_predictions)

__all__ = ["LogIdentResult", "log_identifier", "backbone_identifier", "LOG_RESIDUAL_CANDIDATES", "identify_log", "split_experiments", "clip_bounds", "write_log_outputs", "LOG_HNFN", "LOG_CANDIDATES",
           "LOG_CANDIDATES_LOCAL_LINEAR", "LOCAL_LINEAR_RIDGE_FACTOR"]

# the same off-line HNFN settings as the AUV identifier's [choice]
LOG_HNFN: dict = DEFAULT_HNFN
# Ridge factor of the local-linear candidates: the sin/cos/product consequent terms get
# 1e8 × the ridge of the constant and linear ones (relative ridge 1e-6 → 1e2), so each rule
# is in effect a local linear model [choice]. Such a model extrapolates like ARX outside the
# training range, where the trigonometric terms of a free consequent oscillate.
LOCAL_LINEAR_RIDGE_FACTOR: float = 1e8
# Default: the AUV identifier's structure candidates [choice].
LOG_CANDIDATES: tuple[dict, ...] = HNFN_CANDIDATES
# ``local_linear=True``: those plus local-linear versions of its two pure least-squares ones
# (epochs 0: BP would re-grow the nonlinear terms the ridge removes). One candidate is picked
# per sub-model on data set 2 exactly as for the AUV (one-step RMSE). Opt-in [choice]: on the
# KVLCC2 zig-zag the set-2 choice of local-linear models made the free run worse
# (docs/identification.md).
LOG_CANDIDATES_LOCAL_LINEAR: tuple[dict, ...] = HNFN_CANDIDATES + tuple(
    {**c, "nonlinear_ridge_factor": LOCAL_LINEAR_RIDGE_FACTOR} for c in HNFN_CANDIDATES if c.get("epochs") == 0)


def log_identifier(log: LogData, *, input_lags: int = 2, output_lags: int = 2, coupling: bool = True, increment: bool = True,
                   hnfn: Mapping | None = None, eta_w: float = 0.009, eta_c: float = 0.1,
                   local_linear: bool = False) -> CoupledIdentifier:
    """An unfitted identifier for the channels of ``log`` (see the module docstring).

    ``local_linear``: add the local-linear candidates (``LOG_CANDIDATES_LOCAL_LINEAR``).
    """
    if input_lags < 1 or output_lags < 1:
        raise ValueError("input_lags and output_lags must be >= 1")
    subs = []
    for o in log.output_names:
        regs = [f"{u}@{l}" if l else u for l in range(input_lags) for u in log.input_names]
        regs += [f"{o}@{l}" if l else o for l in range(output_lags)]
        if coupling:
            regs += [y for y in log.output_names if y != o]
        subs.append(SubModelSpec(o, tuple(regs), increment, eta_w, eta_c, 0.0))
    return CoupledIdentifier(log.input_names, log.output_names, subs, log.dt, hnfn={**LOG_HNFN, **dict(hnfn or {})},
                             hnfn_candidates=_candidates(local_linear))


def _candidates(local_linear: bool) -> tuple[dict, ...]:
    return LOG_CANDIDATES_LOCAL_LINEAR if local_linear else LOG_CANDIDATES


@dataclass
class LogIdentResult:
    log: LogData
    parts: dict
    model: CoupledIdentifier
    arx: ARXModel
    metrics: dict
    predictions: dict = field(default_factory=dict)  # {name: [(n_val, n_out) per validation record]}
    timing_s: dict = field(default_factory=dict)
    sets: dict = field(default_factory=dict)  # {"set1"|"set2"|"validation": [LogData, ...]}


def _jsonable(cand: Mapping) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cand.items()}


def _score(Y, P, names):
    return rmse_per_channel(Y, P, names)


STRUCTURES: tuple[tuple[int, int, bool], ...] = ((1, 1, False), (2, 2, False), (3, 3, False), (1, 1, True), (2, 2, True), (3, 3, True))


# Residual HNFN candidates of the log identifier (``backbone_identifier``): the backbone family's
# two structures (``identifier.RESIDUAL_CANDIDATES``) and a third, local one (entropy threshold 0.1,
# σ_init 0.2), each at the same three ridges [choice, 2026-12-16, from estimation data: a sample's
# entropy is summed over the regressors, so at one threshold the rule count falls as the residual's
# dimension grows — on N–P 4's set 1 the two global structures give 2–4 rules at lag 2 (4 regressors),
# 1–3 at lag 3 and 1–2 at lag 4, and a one-rule HNFN is a sum of one-regressor functions with no
# interaction; σ_init 0.2 gives 3–5 rules at lag 3. The six-sub-model identifier keeps its grid.]
LOG_RESIDUAL_CANDIDATES: tuple[dict, ...] = RESIDUAL_CANDIDATES + tuple(
    {"entropy_threshold": 0.1, "sigma_init": 0.2, "epochs": 0, "ridge": rid} for rid in (1e-3, 1e-2, 1e-1))


def backbone_identifier(input_names, output_names, dt: float, lags: int, hnfn: Mapping | None = None,
                        physics: bool = False, products: Sequence[str] = ()) -> CoupledIdentifier:
    """The default log identifier with lags n: one sub-model per output whose regressors are the ARX
    regressors (every input and every output at lags 0..n−1) and, with ``physics``, the products
    of the outputs at lag 0 (``identifier.physics_terms``); a backbone fitted by least squares
    (linear = ARX(n, n), or with the products at a ridge chosen on data set 2) and an HNFN on its
    residual (candidates ``LOG_RESIDUAL_CANDIDATES``). ``products``: further product
    regressors (``frols.product_pool``; coefficients 0 until the selection gives them one)."""
    base = tuple(input_names) + tuple(output_names)
    regs = lagged_regressors(base, lags) + (physics_terms(output_names) if physics else ())
    regs = regs + tuple(p for p in products if p not in regs)
    subs = [SubModelSpec(o, regs, True, 0.009, 0.1, 0.0) for o in output_names]
    return CoupledIdentifier(input_names, output_names, subs, dt, hnfn={**LOG_HNFN, **dict(hnfn or {})},
                             hnfn_candidates=LOG_RESIDUAL_CANDIDATES, backbone=True, y_clip=BACKBONE_Y_CLIP,
                             x_clip=BACKBONE_X_CLIP)


def _as_logs(x) -> list[LogData]:
    if x is None:
        return []
    return list(x) if isinstance(x, (list, tuple)) else [x]


def split_experiments(logs: Sequence[LogData], validation: Sequence[LogData], split: Sequence[float]) -> dict[str, list[LogData]]:
    """Data sets 1 and 2 and validation, each a list of records (one per experiment).

    Without separate validation records every log is split contiguously by ``split``; with them,
    every log is split into set 1 / set 2 in the ratio split[0] : split[1] and the validation
    records are used whole. No record is ever joined to another.
    """
    if validation:
        f1 = split[0] / (split[0] + split[1])
        fr = (f1, 1.0 - f1)
        sets: dict[str, list[LogData]] = {"set1": [], "set2": [], "validation": list(validation)}
        for lg in logs:
            k = int(round(fr[0] * lg.n))
            if k < 10 or lg.n - k < 10:
                raise LogError(f"{lg.source}: too short to split into data sets 1 and 2 ({lg.n} samples)")
            sets["set1"].append(lg.slice(0, k))
            sets["set2"].append(lg.slice(k, lg.n))
        return sets
    sets = {"set1": [], "set2": [], "validation": []}
    for lg in logs:
        parts = split_log(lg, split)
        for k in sets:
            sets[k].append(parts[k])
    return sets


def identify_log(log, *, validation=None, split: Sequence[float] = (0.6, 0.2, 0.2), structure: tuple[int, int, bool] | str = "auto",
                 increment: bool = True, hnfn: Mapping | None = None,
                 progress: Callable[[str], None] | None = None, local_linear: bool = False,
                 physics: bool = False) -> LogIdentResult:
    """Fit the HNFN identifier and the ARX baseline on ``log`` and score both on validation.

    ``log``: one :class:`LogData` or a list (several experiments, same channels); ``validation``:
    separate validation record(s), else the last part of each log (``split``).

    Default (backbone family): lags n ∈ 1..4 (the ARX order range), each a linear ARX(n, n)
    backbone plus an HNFN on its residual, with every choice (lags, residual candidate per
    output, simulation-error training) made by blocked cross-validation over the estimation
    records (data sets 1 + 2, :func:`~hnfn_auv.ident.crossval.select_cv`); the model is the
    chosen structure refitted on the estimation records; the ARX baseline is the ARX(n, n) the
    same cross-validation chose, fitted on the same records; the validation records are scored
    only.
    ``physics=True``: the sub-models also carry the product regressors of the outputs
    (``identifier.physics_terms``), offered as alternative backbones; this family keeps the
    single hold-out of data set 2 (:func:`~hnfn_auv.ident.identifier.select_lags`). Off by
    default: measured 2026-12-16 it did not help on the real logs with one hold-out and lost on
    KVLCC2 (docs/benchmarks.md).
    ``local_linear=True`` or an explicit ``structure`` runs the earlier HNFN-only family
    (``STRUCTURES``, optionally with local-linear candidates).
    """
    say = progress or (lambda msg: None)
    logs = _as_logs(log)
    vals = _as_logs(validation)
    _check_same_channels(logs + vals)
    for lg in logs + vals:
        _check_magnitudes(lg)
    sets = split_experiments(logs, vals, split)
    P1, P2, PV = sets["set1"], sets["set2"], sets["validation"]
    U1, Y1, U2, Y2 = [p.U for p in P1], [p.Y for p in P1], [p.U for p in P2], [p.Y for p in P2]
    ref = logs[0]
    t0 = time.perf_counter()
    legacy = local_linear or structure != "auto"
    if legacy:
        candidates = STRUCTURES if structure == "auto" else (tuple(structure),)
        best, best_err, tried = None, np.inf, {}
        for il, ol, cp in candidates:
            model = log_identifier(ref, input_lags=il, output_lags=ol, coupling=cp, increment=increment, hnfn=hnfn,
                                   local_linear=local_linear)
            say(f"HNFN (input lags {il}, output lags {ol}, coupling {cp}): structure + BP on set 1, DE on set 2")
            model.fit(U1, Y1, None, U2, Y2, None)
            err = float(np.sqrt(np.mean(model.holdout_errors(U2, Y2, None, "free_run") ** 2)))
            tried[f"{il},{ol},{cp}"] = err
            if err < best_err:
                best, best_err, best_struct = model, err, (il, ol, cp)
        if best is None:
            raise ValueError(f"{ref.source}: no HNFN structure gave a finite free-run prediction on data set 2")
        model = best
        struct_info = {"family": "hnfn", "input_lags": best_struct[0], "output_lags": best_struct[1], "coupling": best_struct[2],
                       "set2_free_run_nrmse_tried": tried}
    else:
        make = lambda n: backbone_identifier(ref.input_names, ref.output_names, ref.dt, n, hnfn, physics=physics)  # noqa: E731
        if physics:  # the opt-in product family keeps the single hold-out of data set 2
            model, tried = select_lags(make, U1, Y1, None, U2, Y2, None, LAG_RANGE, say)
        else:  # the default: blocked cross-validation over the estimation records
            pool = product_pool(ref.output_names)  # products of the outputs only: with the inputs see docs/identification.md
            with_products = lambda n: backbone_identifier(ref.input_names, ref.output_names, ref.dt, n, hnfn, products=pool)  # noqa: E731
            model, tried = select_cv(make, U1, Y1, U2, Y2, LAG_RANGE, say, products=with_products)
        struct_info = {"family": "linear backbone + HNFN residual", "lags": model.max_lag + 1,
                       "selection_rule": "single hold-out (data set 2)" if physics else "blocked cross-validation", "tried": tried,
                       "arx_reference": model.arx_reference_, "residual_candidate": dict(model.selected_),
                       "selection": getattr(model, "selection_", {}), "simulation_training": getattr(model, "sim_training_", {})}
    t_hnfn = time.perf_counter() - t0
    t0 = time.perf_counter()
    if legacy or physics:
        say("linear ARX: least squares on set 1, orders chosen on set 2 (free run)")
        arx = ARXModel.select(Y1, U1, Y2, U2)
    else:  # the ARX(n, n) the cross-validation chose (its reference), fitted on the records the HNFN's final fit used
        say("linear ARX: least squares on the HNFN's records, orders chosen by the blocked cross-validation")
        arx = reference_arx(model, [np.vstack([a, b]) for a, b in zip(Y1, Y2)], [np.vstack([a, b]) for a, b in zip(U1, U2)], Y1, U1)
    t_arx = time.perf_counter() - t0
    names = ref.output_names
    metrics: dict = {"hnfn": {}, "arx": {}}
    preds: dict = {}
    # both start from the same measured first k0 samples of every record and are scored after them
    k0 = max(model.max_lag + 1, arx.na, arx.nb)
    Yv = np.vstack([p.Y[k0:] for p in PV])
    for mode in MODES:
        P = [model.predict(p.U, p.Y, None, mode, p.n_s, n_initial=k0) for p in PV]
        Q = [arx.simulate(p.Y, p.U, mode, p.n_s, n_initial=k0) for p in PV]
        metrics["hnfn"][mode] = _score(Yv, np.vstack([x[k0:] for x in P]), names)
        metrics["arx"][mode] = _score(Yv, np.vstack([x[k0:] for x in Q]), names)
        preds[f"hnfn_{mode}"] = P
        preds[f"arx_{mode}"] = Q
    sd = {n: float(np.nanstd(Yv[:, i])) for i, n in enumerate(names)}
    fr_h, fr_a = metrics["hnfn"]["free_run"], metrics["arx"]["free_run"]
    metrics["free_run_ratio_hnfn_to_arx"] = {n: (fr_h[n] / fr_a[n] if fr_a[n] and np.isfinite(fr_a[n]) else None) for n in names}
    metrics["validation_std"] = sd
    metrics["free_run_within_estimation_range"] = _within_range(sets, preds, names, k0)
    metrics["hnfn_beats_arx_free_run"] = {n: bool(np.isfinite(fr_h[n]) and fr_h[n] < fr_a[n]) for n in names}
    metrics["n_rules"] = model.n_rules
    metrics["hnfn_structure"] = struct_info
    if legacy:
        cands = _candidates(local_linear)
        metrics["hnfn_candidate"] = {o: _jsonable(cands[i]) for o, i in getattr(model, "selected_", {}).items()}
    else:
        metrics["hnfn_candidate"] = {o: ("none (pure backbone)" if i < 0 else _jsonable(model.hnfn_candidates[i]))
                                     for o, i in model.selected_.items()}
    metrics["regressors"] = {sm.output: list(sm.regressors) for sm in model.submodels}
    metrics["arx_orders"] = {"na": arx.na, "nb": arx.nb}
    metrics["n_s"] = PV[0].n_s
    metrics["split"] = {k: [{"source": p.source, "n": p.n, "t0": float(p.t[0] + 0.0)} for p in v] for k, v in sets.items()}
    metrics["diagnostics"] = _diagnostics(model, sets, preds, names, k0)
    return LogIdentResult(log=ref, parts={k: v[0] for k, v in sets.items()}, model=model, arx=arx, metrics=metrics, predictions=preds,
                          timing_s={"hnfn_fit": t_hnfn, "arx_fit": t_arx}, sets=sets)


WITHIN_RANGE_MIN = 10  # samples: fewer scored before the first input excursion give no score


def _within_range(sets, preds, names, k0) -> dict:
    """The validation free run scored only before each record's first input excursion
    (``metrics.first_input_excursion``): HNFN and ARX from the same k0 measured samples, every
    input so far within the estimation records' range. [choice: a free run carries an
    extrapolation's error on after it, so the score stops at the first sample an input leaves the
    range rather than skipping such samples; it reports, it chooses nothing — the default's score is
    the whole record's. The glider dive's validation part leaves the thruster's range at its sample
    186 of 236 (t = 9048 s): its miss of ≤ 0.9 × ARX is then split into what the estimation data covers
    and what it does not (docs/benchmarks.md, "Glider: output × input products")]"""
    Ue = np.vstack([p.U for p in sets["set1"] + sets["set2"]])
    cut = [first_input_excursion(p.U, Ue) for p in sets["validation"]]
    n = sum(max(c - k0, 0) for c in cut)
    out: dict = {"samples": int(n), "of": int(sum(max(p.n - k0, 0) for p in sets["validation"])),
                 "first_excursion_time": [float(p.t[c]) if c < p.n else None for p, c in zip(sets["validation"], cut)]}
    if n < WITHIN_RANGE_MIN:
        return {**out, "hnfn": None, "arx": None, "ratio_hnfn_to_arx": None}
    Y = np.vstack([p.Y[k0:c] for p, c in zip(sets["validation"], cut) if c > k0])
    h, a = ([np.vstack([P[k0:c] for P, c in zip(preds[f"{m}_free_run"], cut) if c > k0]) for m in ("hnfn", "arx")])
    sh, sa = _score(Y, h, names), _score(Y, a, names)
    return {**out, "hnfn": sh, "arx": sa,
            "ratio_hnfn_to_arx": {o: (sh[o] / sa[o] if sa[o] and np.isfinite(sa[o]) else None) for o in names}}


MAX_ABS_VALUE = 1e100  # larger numbers overflow the squares of the least-squares fits


def _check_magnitudes(lg: LogData) -> None:
    for names, M in ((lg.input_names, lg.U), (lg.output_names, lg.Y)):
        for j, n in enumerate(names):
            col = M[:, j]
            fin = col[np.isfinite(col)]
            big = float(np.max(np.abs(fin))) if fin.size else 0.0
            if big > MAX_ABS_VALUE:
                src = lg.columns.get(n, n)
                raise LogError(f"{lg.source}: column {src!r} holds values up to {big:.3g}; numbers above {MAX_ABS_VALUE:.0e} "
                               "overflow the least-squares fits, rescale the column (e.g. other units)")


def _check_same_channels(logs: Sequence[LogData]) -> None:
    if not logs:
        raise LogError("no data: give at least one log")
    a = logs[0]
    for b in logs[1:]:
        if b.input_names != a.input_names or b.output_names != a.output_names:
            raise LogError(f"{b.source}: channels {b.input_names} -> {b.output_names} differ from {a.source}'s "
                           f"{a.input_names} -> {a.output_names}; every record needs the same column mapping")
        if abs(b.dt - a.dt) > 1e-9 * max(a.dt, 1.0):
            raise LogError(f"{b.source}: sample time {b.dt} s differs from {a.source}'s {a.dt} s; give --dt")


def clip_bounds(model: CoupledIdentifier, lim: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The prediction guard of every output (the y_clip range around its own lag-0 regressor);
    ``lim=1`` gives the range of that output in the model's training pairs (data set 1)."""
    lo = np.full(model.n_outputs, -np.inf)
    hi = np.full(model.n_outputs, np.inf)
    lim = model.y_clip if lim is None else float(lim)
    for j, sm in enumerate(model.submodels):
        o, r = model.output_names.index(sm.output), model._own_row(j)
        if r >= 0 and lim > 0:
            off, sc = model._RF[r, RF_OFFSET], model._RF[r, RF_SCALE]
            lo[o], hi[o] = off - lim * sc, off + lim * sc
    return lo, hi


def _diagnostics(model, sets, preds, names, k0) -> dict:
    """Excursions outside the training range, stuck/clipped predictions, residual correlations,
    and inputs that barely move in the validation part."""
    Ytr = np.vstack([p.Y for p in sets["set1"] + sets["set2"]])
    lo, hi = np.nanmin(Ytr, axis=0), np.nanmax(Ytr, axis=0)
    clo, chi = clip_bounds(model)
    out: dict = {"excursions": {}, "stuck_or_clipped": {}, "residuals": {}, "warnings": []}
    for mode in ("free_run", "sspm"):
        ex, st = {}, {}
        for r, p in enumerate(sets["validation"]):
            P = preds[f"hnfn_{mode}"][r]
            ex[p.source if len(sets["validation"]) == 1 else f"{r}:{p.source}"] = excursions(p.t, P, lo, hi, names)
            st[p.source if len(sets["validation"]) == 1 else f"{r}:{p.source}"] = stuck_predictions(p.t, p.Y, P, names, clo, chi)
        out["excursions"][mode] = ex
        out["stuck_or_clipped"][mode] = st
        for rec, per in st.items():
            for n, info in per.items():
                if info["stuck"]:
                    out["warnings"].append(f"HNFN {mode} prediction of {n} is stuck from t = {info['stuck_from']:.6g} "
                                           f"for {info['stuck_samples']} samples ({rec})")
                if info["clipped"]:
                    out["warnings"].append(f"HNFN {mode} prediction of {n} hit its guard {info['clipped']} times, first at "
                                           f"t = {info['first_clipped_time']:.6g} ({rec})")
        for rec, per in ex.items():
            for n, info in per.items():
                if info["count"] and mode == "free_run":
                    out["warnings"].append(f"HNFN free-run prediction of {n} left the training range "
                                           f"{info['count']} times, first at t = {info['first_time']:.6g} ({rec})")
    # residual analysis of the one-step prediction errors on validation (records joined only
    # after each was simulated on its own; the join adds at most a few lags of cross terms)
    for mode in ("one_step", "free_run"):
        E = np.vstack([p.Y[k0:] - preds[f"hnfn_{mode}"][r][k0:] for r, p in enumerate(sets["validation"])])
        Uv = np.vstack([p.U[k0:] for p in sets["validation"]])
        out["residuals"][mode] = {n: residual_correlations(E[:, i], Uv, sets["validation"][0].input_names)
                                  for i, n in enumerate(names)}
    Ue = np.vstack([p.U for p in sets["set1"] + sets["set2"]])
    Uv = np.vstack([p.U for p in sets["validation"]])
    out["warnings"] += excitation_warnings(Ue, Uv, sets["validation"][0].input_names)
    out["inputs_outside_estimation_range"] = {}
    for r, p in enumerate(sets["validation"]):
        rec = p.source if len(sets["validation"]) == 1 else f"{r}:{p.source}"
        out["inputs_outside_estimation_range"][rec], msgs = input_range_excursions(p.t, p.U, Ue, p.input_names)
        out["warnings"] += [f"{m} ({rec})" for m in msgs]
    return out


def write_log_outputs(res: LogIdentResult, out: Path) -> list[Path]:
    """Model JSON, metrics.json, predictions.parquet and figures into ``out`` (atomic writes)."""
    from hnfn_auv.ident.plots import residual_figure, save_figures, series_figure
    from hnfn_auv.io import write_json, write_parquet

    out = Path(out)
    files = [res.model.save(out / "model.json"), write_json(out / "arx.json", res.arx.to_dict())]
    meta = {"data": res.log.summary(), "metrics": res.metrics, "timing_s": res.timing_s,
            "units": {n: res.log.units.get(n, "as in the file") for n in res.log.output_names},
            "modes": {"one_step": "measurement fed back at every sample",
                      "sspm": f"measurement fed back every N_s = {res.parts['validation'].n_s} samples (or when one exists)",
                      "free_run": "only the initial samples measured"},
            "scored_on": "validation part only (never used for training or selection)",
            "warnings": res.metrics["diagnostics"]["warnings"]}
    files.append(write_json(out / "metrics.json", meta))
    PV = res.sets.get("validation") or [res.parts["validation"]]
    cols: dict = {"record": np.concatenate([np.full(p.n, r) for r, p in enumerate(PV)]),
                  "t": np.concatenate([p.t for p in PV])}
    for j, u in enumerate(PV[0].input_names):
        cols[f"input_{u}"] = np.concatenate([p.U[:, j] for p in PV])
    for i, n in enumerate(PV[0].output_names):
        cols[f"measured_{n}"] = np.concatenate([p.Y[:, i] for p in PV])
        for name, Ps in res.predictions.items():
            cols[f"{name}_{n}"] = np.concatenate([P[:, i] for P in Ps])
    files.append(write_parquet(out / "predictions.parquet", cols, metadata={"source": res.log.source, "dt": str(PV[0].dt)}))
    pv = PV[0]
    labels = [f"{n} ({res.log.units[n]})" if n in res.log.units else n for n in pv.output_names]
    name = Path(pv.source).name
    figs = {
        "validation_free_run": series_figure(pv.t, pv.Y, {"HNFN free run": res.predictions["hnfn_free_run"][0],
                                                          "ARX free run": res.predictions["arx_free_run"][0]}, labels,
                                             f"{name}: validation, free run"),
        "validation_sspm": series_figure(pv.t, pv.Y, {"HNFN SSPM": res.predictions["hnfn_sspm"][0], "ARX SSPM": res.predictions["arx_sspm"][0]},
                                         labels, f"{name}: validation, SSPM (N_s = {pv.n_s})"),
        "residuals_one_step": residual_figure(res.metrics["diagnostics"]["residuals"]["one_step"],
                                              f"{name}: one-step residuals on validation, correlations and 95 % bounds"),
    }
    files += save_figures(figs, out)
    return files
