"""The paper's identification experiments on our plant (the paper's §3.5, Tables 3–5, Fig. 8–11).

``identify_paper()`` runs everything and returns an :class:`IdentPaperResult`:

- ``offline``: each input set as the backbone family (linear backbone + HNFN residual, lags 1..4;
  ``auv.fit_auv_identifier``) with every choice made by the log identifier's blocked
  cross-validation over data sets 1 and 2 and the chosen structure refitted on both, the frozen
  model validated on a fresh realisation (Table 3, Fig. 9). The input sets: ``paper`` (the
  paper's §3.3 regressors as the residual HNFN's premises on a backbone over every measured
  signal: ours, it contains ARX), ``paper-regressors`` (the paper's regressors alone: the paper's
  structure, beside ours as in the paper's Tables 3–5) and ``extended`` (ours);
- ``online``: the off-line model adapting sample by sample along the validation run, in
  parallel with the plant (Table 4, Fig. 11; Table 4 learning rates);
- ``noise_5pct``: every data set measured with 5 % sensor noise (std = 5 % of each channel's
  RMS); the model is trained and adapted on noisy data and scored against the true velocities;
- ``hydro_plus_25pct`` / ``hydro_plus_50pct``: the plant's added-mass and damping coefficients
  +25 % / +50 % (Table 5, Fig. 10); the nominal off-line model adapts on-line.

Every RMSE is per channel (u, v, w in m/s; p, q, r in deg/s), per prediction mode (one_step, sspm
with N_s = sensor period / sample time, free_run), against the noise-free plant velocities.
The ``results`` dict has the layout of ``results.json``'s ``identification`` block.

Because the plant is open loop (the identifier does not act on it), running the identifier
"in parallel with the plant" is the same as running it along the recorded run, sample by
sample, which is what the compiled loop does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from hnfn_auv.ident.auv import AUVRecord, aux_of, default_n_s, fit_auv_identifier, simulate_auv_record
from hnfn_auv.ident.excitation import ExcitationSpec, paper_excitation
from hnfn_auv.ident.identifier import CoupledIdentifier
from hnfn_auv.ident.metrics import MODES, NU_NAMES, nu_rmse

__all__ = ["CONDITIONS", "IdentPaperResult", "identify_paper", "midrun_change", "QUICK_HNFN"]

CONDITIONS = ("offline", "online", "noise_5pct", "hydro_plus_25pct", "hydro_plus_50pct")
QUICK_HNFN = {"epochs": 10, "de": {"pop_size": 8, "generations": 5}}


@dataclass
class IdentPaperResult:
    """Everything ``identify_paper`` measured."""

    results: dict  # {condition: {mode: {u..r}}} of the primary input set
    by_input_set: dict  # {input set: {condition: {mode: {u..r}}}}
    frozen: dict  # {input set: {condition: {mode: {u..r}}}}: the off-line model without adaptation
    n_rules: dict  # {input set: {output: rules}} (noise condition: its own model)
    n_rules_noise: dict
    n_s: list
    primary: str
    models: dict = field(default_factory=dict)  # {input set: CoupledIdentifier (nominal, off-line)}
    records: dict = field(default_factory=dict)  # {condition: AUVRecord of the validation run}
    predictions: dict = field(default_factory=dict)  # {(input set, condition, mode): (n, 6)}
    timing_s: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    midrun: dict = field(default_factory=dict)  # {input set: midrun_change(...) output}

    def figures(self, titles: bool = True) -> dict:
        """matplotlib figures: Fig. 8 (inputs), 9 (off-line), 10 (+50 %), 11 (on-line).

        ``titles=False`` leaves the titles out (a report puts them in its captions)."""
        from hnfn_auv.ident.plots import excitation_figure, velocities_figure

        rec = self.records["offline"]
        p = self.primary
        figs = {"fig08_excitation": excitation_figure(rec.t, rec.tau, "Excitation of the validation run (cf. the paper's Fig. 8)"
                                                      if titles else "")}
        for name, cond, mode, title in (
            ("fig09_offline_free_run", "offline", "free_run", "Off-line HNFN model, free run on validation data (cf. the paper's Fig. 9)"),
            ("fig09_offline_sspm", "offline", "sspm", "Off-line HNFN model, SSPM on validation data"),
            ("fig11_online_sspm", "online", "sspm", "On-line HNFN model, SSPM (cf. the paper's Fig. 11)"),
            ("fig10_online_hydro_plus_50pct", "hydro_plus_50pct", "sspm", "On-line HNFN model, +50 % hydrodynamic coefficients (cf. the paper's Fig. 10)"),
        ):
            r = self.records[cond]
            preds = {f"{s} set": self.predictions[(s, cond, mode)] for s in self.by_input_set if (s, cond, mode) in self.predictions}
            figs[name] = velocities_figure(r.t, r.nu, preds, title + f" [{', '.join(preds)}; primary: {p}]" if titles else "")
        for iset, mr in self.midrun.items():
            figs[f"midrun_change_{iset}"] = velocities_figure(
                mr["t"], mr["nu"], {"on-line": mr["online"], "frozen off-line": mr["frozen"]},
                f"{iset} set: plant coefficients +{mr['pct']:g} % at t = {mr['t_change']:g} s, {mr['mode']} predictions"
                if titles else "")
        return figs


def _records(vehicle, spec: ExcitationSpec, seed: int, noise_pct: float = 0.0, hydro_pct: float = 0.0) -> dict[str, AUVRecord]:
    veh = vehicle.with_hydro_variation(hydro_pct) if hydro_pct else vehicle
    out = {}
    for i, (name, (t, tau)) in enumerate(paper_excitation(seed, spec).items()):
        rec = simulate_auv_record(veh, tau, spec.dt, noise_pct=noise_pct, seed=seed * 100 + i + 1)
        rec.hydro_pct = hydro_pct
        out[name] = rec
    return out


def _fit(iset: str, recs: Mapping[str, AUVRecord], dt: float, hnfn: Mapping, candidates: bool) -> CoupledIdentifier:
    """The six-sub-model identifier of input set ``iset``: backbone family, lags and residuals chosen by
    blocked cross-validation over data sets 1 and 2 (``auv.fit_auv_identifier``); never the validation record.
    Without ``candidates`` (``quick``) also without the product family [choice: the quick mode's
    speed; its search costs 10–15 s CPU per fit on our plant]."""
    return fit_auv_identifier(iset, recs["set1"], recs["set2"], dt, hnfn=hnfn, candidates=candidates,
                              products=None if candidates else False)


# [choice: the full run's fits (every input set on nominal and on noisy data) are independent and
# deterministic, so they run one per process on every core, and each worker's model is the one
# this process would fit, bit for bit (tests/test_ident_speed.py). The workers are forked when this
# process runs a single thread (they start at once with the compiled kernels loaded, and a user's
# script needs no ``if __name__ == "__main__"`` guard), else spawned (nothing inherited, one BLAS
# thread each: the CLI's progress display runs a thread, and forking a threaded process can
# deadlock). The quick run stays in this process: a worker costs more than its fits]
FIT_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "HNFN_AUV_CV_WORKERS")


def _fit_task(task: tuple) -> tuple[CoupledIdentifier, float]:
    """One fit of :func:`identify_paper` (a worker's task): the model and its wall time (s)."""
    t0 = time.perf_counter()
    model = _fit(*task)
    return model, time.perf_counter() - t0


def _fit_all(tasks: Sequence[tuple], workers: int, say: Callable[[str], None]) -> list[tuple[CoupledIdentifier, float]]:
    """``_fit_task`` of every task, in order: in this process (``workers`` <= 1 or one task) or on a
    pool of ``workers`` spawned processes, the longest tasks first (the order of ``tasks``)."""
    if workers <= 1 or len(tasks) <= 1:
        out = []
        for i, task in enumerate(tasks):
            say(f"training the {task[0]} input set ({i + 1} of {len(tasks)} fits)")
            out.append(_fit_task(task))
        return out
    import multiprocessing as mp
    import os
    import threading
    from concurrent.futures import ProcessPoolExecutor, as_completed

    start = "fork" if threading.active_count() == 1 and "fork" in mp.get_all_start_methods() else "spawn"

    saved = {k: os.environ.get(k) for k in FIT_THREAD_ENV}
    for k in FIT_THREAD_ENV:  # the workers are spawned with this environment: one thread each
        os.environ.setdefault(k, "1")
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=mp.get_context(start)) as pool:
            say(f"training {len(tasks)} fits on {min(workers, len(tasks))} processes")
            futs = {pool.submit(_fit_task, task): i for i, task in enumerate(tasks)}
            out: list = [None] * len(tasks)
            for n, fut in enumerate(as_completed(futs)):
                out[futs[fut]] = fut.result()
                say(f"{n + 1} of {len(tasks)} fits done")
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return out


def _score(rec: AUVRecord, pred: np.ndarray) -> dict[str, float]:
    return nu_rmse(rec.nu[1:], pred[1:])


def identify_paper(quick: bool = False, seed: int = 0, input_sets: Sequence[str] = ("paper", "paper-regressors", "extended"),
                   primary: str = "paper",
                   vehicle: str = "unsw-canberra", dt: float = 0.1, hnfn: Mapping | None = None,
                   progress: Callable[[str], None] | None = None, workers: int | None = None) -> IdentPaperResult:
    """Run the off-line, on-line and robustness experiments (see the module docstring).

    ``quick`` trains with fewer BP epochs and DE generations and without the candidate search
    (for tests and quick reproduction runs); every number is still measured, on a cheaper model.
    ``workers``: processes for the fits (each input set on nominal and on noisy data, independent);
    default one per core for the full run and 1 (this process) with ``quick``. The models and
    every number are the same whatever the count.
    """
    import os

    from hnfn_auv.vehicle import load_vehicle

    if primary not in input_sets:
        raise ValueError(f"primary input set {primary!r} is not among {list(input_sets)}")
    if workers is None:
        workers = 1 if quick else (os.cpu_count() or 1)
    if int(workers) < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers}")
    say = progress or (lambda msg: None)
    veh = load_vehicle(vehicle)
    spec = ExcitationSpec(dt=dt)
    n_s = default_n_s(dt)
    hn = {**(QUICK_HNFN if quick else {}), **dict(hnfn or {})}
    timing: dict[str, float] = {}

    t0 = time.perf_counter()
    say("simulating the plant: nominal, 5 % noise, +25 %, +50 %")
    nominal = _records(veh, spec, seed)
    noisy = _records(veh, spec, seed, noise_pct=5.0)
    # the noisy runs must be the same motions as the nominal ones: same excitation, same plant
    if not all(np.array_equal(noisy[k].nu, nominal[k].nu) for k in noisy):
        raise RuntimeError("identify_paper: the noisy runs do not reproduce the nominal motions")
    varied = {25: _records(veh, spec, seed, hydro_pct=25.0)["validation"], 50: _records(veh, spec, seed, hydro_pct=50.0)["validation"]}
    timing["simulate"] = time.perf_counter() - t0
    val = {"offline": nominal["validation"], "online": nominal["validation"], "noise_5pct": noisy["validation"],
           "hydro_plus_25pct": varied[25], "hydro_plus_50pct": varied[50]}

    by_set: dict = {}
    frozen: dict = {}
    rules: dict = {}
    rules_noise: dict = {}
    models: dict = {}
    preds: dict = {}
    midrun: dict = {}
    # every input set on nominal and on noisy data (blocked cross-validation over data sets 1 and 2;
    # the validation records are not sent); the two-set product families (paper, extended) first
    est = {k: nominal[k] for k in ("set1", "set2")}, {k: noisy[k] for k in ("set1", "set2")}
    order = sorted(input_sets, key=lambda s: s == "paper-regressors")
    tasks = [(iset, recs, dt, hn, not quick) for iset in order for recs in est]
    t0 = time.perf_counter()
    fits = dict(zip([(iset, i) for iset in order for i in range(2)], _fit_all(tasks, int(workers), say)))
    timing["train_wall"] = time.perf_counter() - t0
    timing["train_workers"] = min(int(workers), len(tasks))
    for iset in input_sets:
        (model, t_nom), (model_noise, t_noisy) = fits[(iset, 0)], fits[(iset, 1)]
        timing[f"train_{iset}"] = t_nom + t_noisy  # (the two fits' own wall times, wherever they ran)
        models[iset] = model
        rules[iset] = model.n_rules
        rules_noise[iset] = model_noise.n_rules
        t0 = time.perf_counter()
        res: dict = {c: {} for c in CONDITIONS}
        frz: dict = {c: {} for c in CONDITIONS}
        for cond in CONDITIONS:
            rec = val[cond]
            m = model_noise if cond == "noise_5pct" else model
            A = aux_of(m, rec)
            for mode in MODES:
                P_frozen = m.predict(rec.tau, rec.nu_meas, A, mode, n_s)
                frz[cond][mode] = _score(rec, P_frozen)
                if cond == "offline":
                    P = P_frozen
                else:
                    P, _ = m.run_online(rec.tau, rec.nu_meas, A, mode, n_s)
                res[cond][mode] = _score(rec, P)
                preds[(iset, cond, mode)] = P
        by_set[iset] = res
        frozen[iset] = frz
        midrun[iset] = midrun_change(model, veh, 25.0, 50.0, mode="one_step", dt=dt)
        timing[f"evaluate_{iset}"] = time.perf_counter() - t0
    return IdentPaperResult(results=by_set[primary], by_input_set=by_set, frozen=frozen, n_rules=rules, n_rules_noise=rules_noise,
                            n_s=[int(v) for v in n_s], primary=primary, models=models, records=val, predictions=preds,
                            timing_s=timing, settings={"quick": quick, "seed": seed, "dt": dt, "vehicle": vehicle,
                                                       "input_sets": list(input_sets), "hnfn": hn}, midrun=midrun)


def midrun_change(model: CoupledIdentifier, vehicle, pct: float = 25.0, t_change: float = 50.0, duration: float = 100.0,
                  seed: int = 7, mode: str = "sspm", dt: float | None = None) -> dict:
    """The plant's hydrodynamic coefficients jump by ``pct`` % at ``t_change``: on-line vs frozen.

    Returns ``{"t", "nu", "online", "frozen"}`` (predictions, (n, 6)) and the RMSE of both
    models before the change, just after it (first 10 s) and at the end (last 20 s), per channel.
    """
    dt = dt or model.dt
    spec = ExcitationSpec(duration=duration, dt=dt)
    t, tau = paper_excitation(seed, spec)["validation"]
    rec = simulate_auv_record(vehicle, tau, dt, change_at=t_change, vehicle_after=vehicle.with_hydro_variation(pct), seed=seed)
    n_s = default_n_s(dt)
    A = aux_of(model, rec)
    P_frozen = model.predict(rec.tau, rec.nu_meas, A, mode, n_s)
    P_online, adapted = model.run_online(rec.tau, rec.nu_meas, A, mode, n_s)
    k_c = int(round(t_change / dt))
    k_10 = k_c + int(round(10.0 / dt))
    k_end = rec.t.size - int(round(20.0 / dt))
    windows = {"before": slice(1, k_c), "after_10s": slice(k_c, k_10), "last_20s": slice(k_end, rec.t.size)}
    out = {"t": rec.t, "nu": rec.nu, "online": P_online, "frozen": P_frozen, "t_change": t_change, "pct": pct, "mode": mode}
    for name, P in (("online", P_online), ("frozen", P_frozen)):
        out[f"rmse_{name}"] = {w: nu_rmse(rec.nu[sl], P[sl]) for w, sl in windows.items()}
    return out


_UNITS = {"u": "m/s", "v": "m/s", "w": "m/s", "p": "deg/s", "q": "deg/s", "r": "deg/s"}
_TITLES = {
    "offline": "Off-line model on validation data (cf. the paper's Table 3)",
    "online": "On-line model along the validation run (cf. the paper's Table 4)",
    "noise_5pct": "On-line model, 5 % sensor noise (cf. the paper's Table 5, row Noise)",
    "hydro_plus_25pct": "On-line model, +25 % hydrodynamic coefficients (cf. the paper's Table 5, row Mass Var.)",
    "hydro_plus_50pct": "On-line model, +50 % hydrodynamic coefficients (cf. the paper's Fig. 10; no table in the paper)",
}


def _fmt(x) -> str:
    if x is None or not np.isfinite(x):
        return "—"
    if x == 0:
        return "0"
    return f"{x:.3g}" if 1e-3 <= abs(x) < 1e4 else f"{x:.2e}"


def markdown_tables(res: IdentPaperResult, paper: Mapping | None = None) -> str:
    """Tables 3–5 for our plant: every input set and mode, the frozen model beside the on-line
    one, the paper's numbers (``paper`` = {condition: {mode: {u..r}}}) underneath."""
    paper = paper or {}
    lines = []
    for cond in CONDITIONS:
        lines += [f"### {_TITLES[cond]}", "", "| model | mode | " + " | ".join(f"{s} ({_UNITS[s]})" for s in NU_NAMES) + " |",
                  "|---|---|" + "---|" * 6]
        for iset, table in res.by_input_set.items():
            for mode in MODES:
                row = table[cond][mode]
                lines.append(f"| {iset} set{', on-line' if cond != 'offline' else ''} | {mode} | " + " | ".join(_fmt(row[s]) for s in NU_NAMES) + " |")
            if cond not in ("offline",):
                for mode in MODES:
                    row = res.frozen[iset][cond][mode]
                    lines.append(f"| {iset} set, frozen off-line | {mode} | " + " | ".join(_fmt(row[s]) for s in NU_NAMES) + " |")
        for mode, row in (paper.get(cond) or {}).items():
            lines.append(f"| **the paper** | {mode} | " + " | ".join(_fmt(row.get(s)) for s in NU_NAMES) + " |")
        lines.append("")
    lines += ["### Rule counts (structure generation, at most 5 per sub-model as in the paper)", "",
              "| input set | " + " | ".join(NU_NAMES) + " |", "|---|" + "---|" * 6]
    for iset, rules in res.n_rules.items():
        lines.append(f"| {iset} | " + " | ".join(str(rules[s]) for s in NU_NAMES) + " |")
        lines.append(f"| {iset}, noisy data | " + " | ".join(str(res.n_rules_noise[iset][s]) for s in NU_NAMES) + " |")
    lines += ["", "The paper: five rules in every sub-model.", "",
              "### SSPM cost relative to one-step (RMSE ratio sspm / one_step, off-line model)", "",
              "| input set | " + " | ".join(NU_NAMES) + " |", "|---|" + "---|" * 6]
    for iset, table in res.by_input_set.items():
        o, s = table["offline"]["one_step"], table["offline"]["sspm"]
        lines.append(f"| {iset} | " + " | ".join(_fmt(s[c] / o[c]) if o[c] else "—" for c in NU_NAMES) + " |")
    lines += ["", f"N_s per channel (u, v, w, p, q, r): {res.n_s} (sensor period / sample time)."]
    return "\n".join(lines) + "\n"


def free_run_diagnostics(res: IdentPaperResult) -> dict:
    """Per input set, the off-line model's free run on the validation run: predictions outside the
    training range (count, first time), at the prediction guard or stuck (e.g. a channel held at a
    constant while the plant moves) — ``metrics.excursions`` / ``metrics.stuck_predictions``."""
    from hnfn_auv.ident.from_logs import clip_bounds
    from hnfn_auv.ident.metrics import excursions, stuck_predictions

    out = {}
    rec = res.records["offline"]
    for iset, m in res.models.items():
        P = res.predictions[(iset, "offline", "free_run")]
        lo, hi = clip_bounds(m)
        tlo, thi = clip_bounds(m, 1.0)  # the training range of each output (data set 1)
        out[iset] = {"excursions": excursions(rec.t, P, tlo, thi, NU_NAMES),
                     "stuck_or_clipped": stuck_predictions(rec.t, rec.nu, P, NU_NAMES, lo, hi)}
    return out


def write_paper_outputs(res: IdentPaperResult, out, paper: Mapping | None = None) -> list:
    """results.json, tables.md, models, validation predictions (Parquet) and figures."""
    from pathlib import Path

    from hnfn_auv.ident.plots import save_figures
    from hnfn_auv.io import write_json, write_parquet

    out = Path(out)
    files = []
    doc = {
        "free_run_diagnostics": free_run_diagnostics(res),
        "identification": res.results,
        "identification_by_input_set": res.by_input_set,
        "identification_frozen": res.frozen,
        "primary_input_set": res.primary,
        "n_rules": res.n_rules,
        "n_rules_noisy_data": res.n_rules_noise,
        "n_s": res.n_s,
        "units": _UNITS,
        "scored_against": "noise-free plant velocities",
        "timing_s": res.timing_s,
        "settings": res.settings,
        "midrun_change_plus_25pct_at_50s_one_step": {iset: {"online": mr["rmse_online"], "frozen": mr["rmse_frozen"]}
                                                      for iset, mr in res.midrun.items()},
        "paper": {"identification": dict(paper or {})},
    }
    files.append(write_json(out / "results.json", doc))
    from hnfn_auv.io import atomic_write_text

    files.append(atomic_write_text(out / "tables.md", markdown_tables(res, paper)))
    for iset, m in res.models.items():
        files.append(m.save(out / f"model_{iset}.json"))
    for cond, rec in res.records.items():
        cols = {"t": rec.t, "X": rec.tau[:, 0], "M": rec.tau[:, 1], "N": rec.tau[:, 2]}
        for i, n in enumerate(NU_NAMES):
            cols[f"plant_{n}"] = rec.nu[:, i]
            cols[f"measured_{n}"] = rec.nu_meas[:, i]
        for (iset, c, mode), P in res.predictions.items():
            if c == cond:
                for i, n in enumerate(NU_NAMES):
                    cols[f"{iset}_{mode}_{n}"] = P[:, i]
        files.append(write_parquet(out / f"predictions_{cond}.parquet", cols, metadata={"condition": cond, "units": "SI (rad/s for rates)"}))
    files += save_figures(res.figures(), out)
    return files
