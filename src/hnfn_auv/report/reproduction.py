"""The report of ``hnfn-auv reproduce``: results.json and a self-contained report.html."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hnfn_auv.report.html import Figure, Section, figure_to_png, write_html
from hnfn_auv.report.paper import PAPER_CITATION, PAPER_STRUCTURES
from hnfn_auv.report.readings import control_readings, saturation_readings
from hnfn_auv.report.results import CONTROL_METRICS, build_results, write_results
from hnfn_auv.report.tables import Table, control_table, identification_table, ratio_table, structure_table
from hnfn_auv.report.verdict import broken_model_warnings, claims_table, identification_heatmap

__all__ = ["run_reproduction", "build_report"]


def run_reproduction(out, quick: bool = False, resume: bool = False, force: bool = False, progress: bool = True,
                     config=None, stop_after: str | None = None) -> dict[str, Any]:
    """The whole paper into ``out`` (see :mod:`hnfn_auv.sim.reproduce`), ending with the report."""
    from hnfn_auv.sim.reproduce import reproduce

    return reproduce(out, quick=quick, resume=resume, force=force, progress=progress, config=config,
                     stop_after=stop_after, report_builder=build_report)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rmse_bars(control: Mapping[str, Any]) -> bytes:
    plt = _plt()
    conds = list(control)
    kinds = ("hnfn_adaptive", "hnfn_fixed", "pid")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))  # no title inside: the caption has it
    w = 0.26
    x = np.arange(len(conds))
    for ax, key, lab in zip(axes, ("pitch_rmse_deg", "yaw_rmse_deg"), ("pitch RMSE (deg)", "yaw RMSE (deg)")):
        for j, k in enumerate(kinds):
            v = [control[c].get(k, {}).get(key) for c in conds]
            ax.bar(x + (j - 1) * w, [np.nan if a is None else a for a in v], w, label=k)
        ax.set_xticks(x, conds, rotation=25, ha="right", fontsize=8)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return figure_to_png(fig)


def _read(path: Path) -> Any:
    from hnfn_auv.io import read_json

    return read_json(path) if path.exists() else None


def _load_runs(st_dir: Path, cond: str) -> list[tuple[str, dict[str, np.ndarray]]]:
    runs = []
    for kind in ("hnfn_adaptive", "hnfn_fixed", "pid"):
        f = st_dir / "control" / f"{cond}__{kind}.npz"
        if f.exists():
            with np.load(f) as z:
                runs.append((kind, {k: z[k] for k in z.files}))
    return runs


def _generation_choice(gen: Mapping[str, Any]) -> str:
    st2 = gen["stage2"]
    iset = _set_name(gen.get("identifier_input_set", "paper"))
    what = ("the 3 scaling factors of each loop" if st2.get("search", "gains") == "gains" else
            "the 3 scaling factors of each loop and, per rule, its consequent factor, error-centre shift and width factor")
    s2 = _set_name(gen.get("stage2_input_set", gen.get("identifier_input_set", "paper")))
    txt = (f"Stage 2 simulated the closed loop on the identified model of the {s2} input set and searched {what} "
           f"({st2.get('dimension', 9)} parameters); the adaptive controller takes its plant sensitivity from the "
           f"on-line identifier of the {iset} input set.")
    sel = gen.get("selection") or {}
    costs = sel.get("tuning_path_cost")
    if costs:
        txt += (" Chosen among " + ", ".join(f"{k} (tuning-path J {v:.4g})" for k, v in costs.items())
                + f": {sel.get('chosen')}. Rule: {sel.get('rule')} This choice cost "
                f"{sel.get('extra_evaluations', {}).get('model')} extra model evaluations and "
                f"{sel.get('extra_evaluations', {}).get('plant')} tuning-path runs beyond the PID's budget.")
    return txt


def _set_name(iset: str) -> str:
    """The input-set name as a reader reads it ("paper", or its old name "seed", is the paper's set)."""
    return "paper's" if iset in ("paper", "seed") else str(iset)


def _rolling_rms(t: np.ndarray, e: np.ndarray, window_s: float = 10.0) -> np.ndarray:
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    n = max(1, int(round(window_s / dt)))
    c = np.cumsum(np.concatenate([[0.0], e * e]))
    idx = np.arange(1, e.size + 1)
    lo = np.maximum(0, idx - n)
    return np.sqrt((c[idx] - c[lo]) / (idx - lo))


def _detuned_recovery_png(series: Mapping[str, np.ndarray], chk: Mapping[str, Any]) -> bytes | None:
    """Pitch and yaw error (10 s moving RMS) against time from the detuned start, adaptation off/on."""
    starts = [k for k in chk.get("runs", {}) if k != "generated"]
    if not starts:
        return None
    det = starts[0]
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    found = False
    for start, ls in (("generated", ":"), (det, "-")):
        for k, variant in enumerate(chk["runs"].get(start, {})):
            key = f"{start}__{variant}__"
            if key + "t" not in series:
                continue
            found = True
            t = series[key + "t"]
            for ax, col in zip(axes, ("pitch_error", "yaw_error")):
                ax.plot(t, _rolling_rms(t, np.degrees(series[key + col])), ls, color=f"C{k}", lw=1.1,
                        label=f"{'detuned' if start == det else 'generated'} start, {variant.replace('_', ' ')}")
    if not found:
        plt.close(fig)
        return None
    axes[0].set_ylabel("pitch error, 10 s RMS (deg)")
    axes[1].set_ylabel("yaw error, 10 s RMS (deg)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return figure_to_png(fig)


def _parameter_png(series: Mapping[str, np.ndarray], chk: Mapping[str, Any]) -> bytes | None:
    """Relative change of each loop's consequent weights and centres against time (adaptive runs)."""
    keys = sorted({k.rsplit("__", 1)[0] for k in series if k.endswith("__dW_pitch")})
    keys = [k for k in keys if "adaptive" in k]
    if not keys:
        return None
    plt = _plt()
    loops = [k[len(keys[0]) + 5:] for k in series if k.startswith(keys[0] + "__dW_")]
    fig, axes = plt.subplots(2, len(loops), figsize=(3.6 * len(loops), 5.2), sharex=True, squeeze=False)
    for n, key in enumerate(keys):
        t = series[key + "__t"]
        for j, lp in enumerate(loops):
            for i, (col, lab) in enumerate((("dW", "consequent weights"), ("dC", "centres"))):
                y = series.get(f"{key}__{col}_{lp}")
                if y is None:
                    continue
                axes[i, j].plot(t[: y.size], 100 * y, lw=1.0, color=f"C{n}", label=key.replace("__", ", ").replace("_", " "))
                axes[i, j].set_title(f"{lp}: {lab}", fontsize=9)
                axes[i, j].grid(alpha=0.3)
    for i in range(2):
        axes[i, 0].set_ylabel("change from start (%)")
    for j in range(len(loops)):
        axes[1, j].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return figure_to_png(fig)


def _load_series(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        return {}
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def build_report(out: Path, st_dir: Path, cfg, ctx: Mapping[str, Any], timing: Mapping[str, float]) -> dict[str, Any]:
    """Write ``out/results.json`` and ``out/report.html``; return the results dictionary.

    Page order: verdict (claims table, warnings), identification (heat map, tables, figures),
    controller generation, closed-loop comparison, [fair comparison: report/comparison.py],
    on-line adaptation, what adaptation can do, run timing, versions.
    """
    from hnfn_auv.sim.experiments import CONDITION_SCENARIOS, scenario_for
    from hnfn_auv.sim.figures import plot_angles, plot_errors, plot_path
    from hnfn_auv.sim.scenario import build_path

    t0 = time.perf_counter()
    control_full = ctx["control"]
    control = {c: {k: {m: v.get(m) for m in CONTROL_METRICS} | {"along_track_rmse_m": v.get("along_track_rmse_m"),
                                                               "completed": v.get("completed")}
                       for k, v in by.items()} for c, by in control_full.items()}
    gen = ctx["generation"]
    structures = {loop: {"ours": gen["structures"][loop], "paper": PAPER_STRUCTURES[loop]} for loop in ("surge", "pitch", "yaw")}
    adapt_stats = {c: by["hnfn_adaptive"].get("adaptation") for c, by in control_full.items() if "hnfn_adaptive" in by}
    ident_details = _read(st_dir / "identification.json")
    extra = {
        "quick": bool(cfg.quick),
        "config": cfg.model_dump(mode="json"),
        "structures": structures,
        "generation": {"stage1": gen["stage1"], "stage2": {k: v for k, v in gen["stage2"].items() if k != "history"},
                       "budget": gen["budget"], "references": gen["references"],
                       "identifier_input_set": gen.get("identifier_input_set", "paper"),
                       "stage2_input_set": gen.get("stage2_input_set", "paper"), "selection": gen.get("selection")},
        "pid": {"config": ctx["pid"], "evaluations": ctx.get("pid_evaluations")},
        "identification_details": ident_details,
        "adaptation_check": _read(st_dir / "adaptation_check.json"),
        "adaptation_stats": adapt_stats,
        "control_details": control_full,
    }
    comp = ctx.get("comparison")
    if comp:
        from hnfn_auv.report.comparison import tuning_details, validate_comparison
        from hnfn_auv.sim.comparison import COMPARISON_CONTROLLERS, COMPARISON_METRICS, CONDITION_TEXT

        validate_comparison(comp["summary"], COMPARISON_METRICS, COMPARISON_CONTROLLERS)
        extra["comparison"] = comp["summary"]
        extra["comparison_details"] = {
            "goal": comp.get("goal"), "budget": comp["spec"].get("budget"), "missing": comp["spec"].get("missing"),
            "conditions": {c: CONDITION_TEXT.get(c, c) for c in comp["summary"]},
            "settings": cfg.comparison.model_dump(mode="json"),
            "tuning": tuning_details(comp["spec"]),
            "runs": [{k: v for k, v in r.items() if k != "series"} for r in comp["runs"]],
        }
    timing = dict(timing)
    timing["total"] = float(sum(timing.values()))
    results = build_results(ctx["identification"], control, timing, extra)
    broken = broken_model_warnings((ident_details or {}).get("stuck"))
    results["broken_models"] = broken

    # ---------------------------------------------------------------- sections
    sections: list[Section] = []
    incomplete = [f"{c} / {k}" for c, by in control.items() for k, m in by.items() if m.get("completed") is False]
    warnings = list(broken)
    if incomplete:
        warnings.append("Runs that did not complete (diverged or stopped): " + ", ".join(incomplete) + ".")
    if cfg.quick:
        warnings.append("Quick run: shortened runs and budgets; the numbers are indicative only.")
    sections.append(Section(
        "Verdict",
        warnings=warnings,
        paragraphs=["Each claim of the paper, its criterion, the paper's number, ours and the verdict. The paper's "
                    "vehicle mass properties are unknown (ours are assumed, see docs/vehicle.md) and its PID tuning is "
                    "not described, so absolute numbers are comparable in kind, not digit by digit."],
        tables=[claims_table(results)],
        table_first=True,
    ))

    ident_sec = Section(
        "Identification (paper Tables 3-5, Fig. 8-11)",
        paragraphs=[
            "Six MISO HNFN sub-models (the paper's input sets), trained off-line on one excitation realisation "
            "(entropy structure + BP) and refined by DE on a second; RMSE against the noise-free plant on a third "
            "realisation. On-line: the model keeps adapting along the run (N_s = sensor period / 0.1 s for SSPM). "
            "Each number names its mode. The extended input set is in results.json under identification_details.",
        ],
        html_blocks=[identification_heatmap(results)],
        tables=[identification_table(results, c, f"Identification RMSE: {c}") for c in results["identification"]],
    )
    captions = {
        "fig08_excitation": "Excitation of the validation run (cf. the paper's Fig. 8).",
        "fig09_offline_free_run": "Off-line model in free run on the validation run, plant and each input set "
                                  "(cf. the paper's Fig. 9).",
        "fig09_offline_sspm": "Off-line model, SSPM, on the validation run.",
        "fig11_online_sspm": "On-line model (adapting), SSPM (cf. the paper's Fig. 11).",
        "fig10_online_hydro_plus_50pct": "On-line model on the plant with +50 % hydrodynamic coefficients "
                                         "(cf. the paper's Fig. 10).",
    }
    fig_dir = st_dir / "figures"
    for name, cap in captions.items():
        f = fig_dir / f"{name}.png"
        if f.exists():
            ident_sec.figures.append(Figure(f.read_bytes(), cap))
    sections.append(ident_sec)

    st1 = gen["stage1"]
    st2 = gen["stage2"]
    sections.append(Section(
        "Controller generation (paper Tables 6-8)",
        paragraphs=[
            f"Stage 1: entropy structure generation and BP on the DE-tuned PID's closed-loop data (e, \u0394e) \u2192 u on the "
            f"tuning path ({st1['pitch']['samples']} samples). Stage 2: DE on the closed-loop tracking cost simulated with the "
            f"identified model over {len(gen['references'])} step manoeuvres (not the test path), {gen['budget']['evaluations']} "
            f"evaluations, the same budget the PID tuner had ({ctx.get('pid_evaluations')} evaluations on the true plant). "
            f"Model-based cost: stage 1 {st2['cost_stage1']:.4g} \u2192 stage 2 {st2['cost_stage2']:.4g}.",
            _generation_choice(gen),
            "Rule counts: ours " + ", ".join(f"{k} {gen['structures'][k]['n_rules']}" for k in ("surge", "pitch", "yaw"))
            + "; the paper's surge 4, pitch 3, yaw 3. The maximum rule count defaults to the paper's, so the counts match "
            "by construction whenever the entropy criterion asks for at least that many rules; the centres and widths "
            "are what the data gave.",
        ],
        tables=[structure_table(k, gen["structures"][k], PAPER_STRUCTURES[k]) for k in ("surge", "pitch", "yaw")],
    ))

    figs = [Figure(_rmse_bars(control), "Pitch and yaw RMSE per condition and controller.")]
    for cond in control:
        runs = _load_runs(st_dir, cond)
        if not runs:
            continue
        if cond == "nominal":
            path = build_path(scenario_for(CONDITION_SCENARIOS[cond], cfg.test_duration))
            figs.append(Figure(figure_to_png(plot_path(runs, path)),
                               "Nominal: path in the XY plane (equal scales; o start, x end; dotted box: the zoomed "
                               "turn) and in the XZ plane (cf. the paper's Fig. 13, 15-A)."))
            figs.append(Figure(figure_to_png(plot_angles(runs)),
                               "Nominal: desired and actual pitch and yaw (cf. the paper's Fig. 14)."))
        figs.append(Figure(figure_to_png(plot_errors(runs)),
                           f"{cond}: pitch, yaw, cross-track and depth errors against time (cf. the paper's Fig. 15-B)."))
    sections.append(Section(
        "The paper's setup: closed-loop comparison (the paper's Table 9, Fig. 13-15)",
        paragraphs=[
            "Adaptive HNFN (stage 3 on), the same HNFN with adaptation off, and the DE-tuned PID, flown on the paper's "
            "square path (LOS guidance) under each condition with the same scenario seeds. Errors from the true state."
            + (" Quick run: shortened runs and budgets; numbers are indicative only." if cfg.quick else ""),
        ],
        readings=control_readings(results) + saturation_readings(control_full),
        tables=[control_table(results), ratio_table(results)],
        figures=figs,
    ))

    # the fair comparison of the model-based controllers (report/comparison.py)
    if comp:
        from hnfn_auv.report.comparison import comparison_section
        from hnfn_auv.sim.comparison import COMPARISON_METRICS, CONDITION_TEXT, PAPER_RATIOS

        sections.append(comparison_section(comp, st_dir, cfg, PAPER_RATIOS, CONDITION_TEXT, COMPARISON_METRICS,
                                           quick=bool(cfg.quick)))

    rows = []
    for c, st in adapt_stats.items():
        for loop, v in (st or {}).items():
            if isinstance(v, Mapping):
                rows.append([c, loop, v.get("updates"), v.get("guard_capped"), v.get("rejected"), v.get("saturated"),
                             v.get("samples")])
    chk = _read(st_dir / "adaptation_check.json")
    series = _load_series(st_dir / "adaptation_check.npz")
    ad_figs = []
    png = _parameter_png(series, chk or {}) if chk else None
    if png:
        ad_figs.append(Figure(png, f"Adapted parameters against time ({(chk or {}).get('condition')}): relative change "
                                   "of each loop's consequent weights and membership centres from their start values, "
                                   "for every adaptive run of the adaptation check."))
    sections.append(Section(
        "On-line adaptation",
        paragraphs=["Per condition and loop: adaptation steps, steps where the convergence guard capped the rate, "
                    "rejected non-finite updates, samples with a saturated output (no gradient), of all samples. "
                    "The rates start at 0.05 (paper §4.6)."],
        tables=[Table("Adaptation per condition and loop (adaptive HNFN)",
                      ["condition", "loop", "steps", "guard capped", "rejected", "saturated", "samples"], rows)],
        figures=ad_figs,
    ))
    if chk:
        rows = []
        for start, by in chk["runs"].items():
            for variant, m in by.items():
                rows.append([start, variant, m.get("pitch_rmse_deg"), m.get("yaw_rmse_deg"), m.get("depth_rmse_m"),
                             m.get("cross_track_rmse_m"), "yes" if m.get("completed") else "no"])
        gen_ = chk["runs"].get("generated", {})
        det = next((v for k, v in chk["runs"].items() if k != "generated"), {})
        sentences = []
        try:
            sentences.append(
                f"From the generated controller, adaptation at the paper's rates changes the pitch RMSE from "
                f"{gen_['fixed']['pitch_rmse_deg']:.3g} to {gen_['adaptive']['pitch_rmse_deg']:.3g} deg; from the detuned "
                f"start (pitch and yaw consequents \u00d7{chk['detune']:g}) from {det['fixed']['pitch_rmse_deg']:.3g} to "
                f"{det['adaptive']['pitch_rmse_deg']:.3g} deg (yaw {det['fixed']['yaw_rmse_deg']:.3g} \u2192 "
                f"{det['adaptive']['yaw_rmse_deg']:.3g} deg).")
            fk = f"adaptive_rates_x{chk['rate_factor']:g}"
            sentences.append(
                f"With the rates \u00d7{chk['rate_factor']:g}, pitch RMSE {gen_[fk]['pitch_rmse_deg']:.3g} deg from the generated "
                f"controller and {det[fk]['pitch_rmse_deg']:.3g} deg from the detuned one: the per-sample guard bounds each "
                "one-step correction; it does not by itself prevent the parameters from drifting over a run.")
        except (KeyError, TypeError):
            pass
        rec = _detuned_recovery_png(series, chk)
        sections.append(Section(
            f"What adaptation can do ({chk['condition']}, same scenario)",
            paragraphs=["The generated controller and a deliberately sluggish copy (pitch and yaw consequent weights scaled "
                        f"by {chk['detune']:g}), each with adaptation off, on at the paper's rates, and on with faster rates."],
            readings=sentences,
            tables=[Table("Adaptation check", ["start", "controller", "pitch RMSE (deg)", "yaw RMSE (deg)", "depth RMSE (m)",
                                               "cross-track RMSE (m)", "completed"], rows)],
            figures=[Figure(rec, "Recovery from the detuned start: pitch and yaw error (10 s moving RMS) against time, "
                                 "adaptation off and on (solid), with the generated start for reference (dotted).")]
            if rec else [],
        ))
    run_rows = [[k, v] for k, v in timing.items()]
    sections.append(Section("Run", tables=[Table("Stage timing (s)", ["stage", "seconds"], run_rows)]))
    meta = {"paper": PAPER_CITATION, "quick": "yes" if cfg.quick else "no",
            "vehicle": cfg.vehicle + " (mass properties assumed, see docs/vehicle.md)",
            "hnfn_auv": results["versions"]["hnfn_auv"], "numpy": results["versions"]["numpy"],
            "numba": results["versions"]["numba"]}
    results["timing_s"]["report"] = float(time.perf_counter() - t0)
    write_results(out / "results.json", results)
    write_html(out / "report.html", "hnfn-auv: reproduction of Hassanein et al. (2016)", sections, meta=meta,
               intro=["Our run of the paper's experiments on our simulator, beside the paper's published numbers. "
                      "The verdict comes first; the details follow."])
    return results
