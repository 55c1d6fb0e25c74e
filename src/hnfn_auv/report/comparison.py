"""The fair comparison in the report: ratio-to-PID figure with CIs, errors through one turn, tables.

:func:`comparison_section` is the one entry point the report calls; it returns a
:class:`~hnfn_auv.report.html.Section` (paragraphs, readings, tables and figures) built from the
``comparison`` stage (:mod:`hnfn_auv.sim.comparison`). :func:`validate_comparison` checks the
``results.json["comparison"]`` layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hnfn_auv.report.html import Figure, Section, figure_to_png
from hnfn_auv.report.tables import Table

__all__ = ["comparison_section", "comparison_readings", "validate_comparison", "ratio_figure", "turn_figure",
           "tuning_details", "tuning_figure"]

_LABEL = {"pid": "PID", "hnfn_adaptive": "adaptive HNFN (paper)", "hnfn_fixed": "HNFN, adaptation off",
          "hnfn_2dof": "HNFN 2-DOF", "hnfn_mpc": "HNFN MPC"}
_COLOR = {"pid": "0.4", "hnfn_adaptive": "tab:blue", "hnfn_fixed": "tab:cyan", "hnfn_2dof": "tab:orange",
          "hnfn_mpc": "tab:red"}


def validate_comparison(comp: Mapping[str, Any], metrics, controllers) -> None:
    """Raise ValueError naming the key when ``comp`` is not ``{cond: {ctrl: {metric: {mean, ci95}}, ratio_to_pid}}``."""
    for cond, block in comp.items():
        for kind, entry in block.items():
            if kind not in controllers:
                raise ValueError(f"comparison.{cond}: unknown controller {kind!r}")
            for m in metrics:
                v = entry.get(m)
                if not isinstance(v, Mapping) or "mean" not in v or len(v.get("ci95", ())) != 2:
                    raise ValueError(f"comparison.{cond}.{kind}.{m}: expected {{'mean': .., 'ci95': [lo, hi]}}")
            if kind != "pid":
                r = entry.get("ratio_to_pid")
                if not isinstance(r, Mapping) or any(len(r.get(m, {}).get("ci95", ())) != 2 for m in metrics):
                    raise ValueError(f"comparison.{cond}.{kind}.ratio_to_pid: expected every metric with mean and ci95")


_TUNING_KEYS = ("cost", "initial_cost", "evaluations", "method", "search", "pop_size", "generations", "seed", "history",
                "settings")


def tuning_details(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Per tuned controller of the comparison (``controllers.json``): cost, start cost, counted evaluations,
    the search and the cost of every evaluation in the order run (``history``; the HNFN's is its stage 2)."""
    out = {k: {kk: vv for kk, vv in v.items() if kk in _TUNING_KEYS}
           for k, v in spec.items() if isinstance(v, dict) and k in ("pid", "hnfn_2dof", "hnfn_mpc")}
    if "hnfn" in spec:
        st2 = spec["hnfn"]["stage2"]
        prov = st2.get("provenance", {})
        out["hnfn_fixed"] = {"cost": st2["cost_stage2"], "initial_cost": st2["cost_stage1"],
                             "evaluations": st2["evaluations"], "method": prov.get("method"), "search": prov.get("search"),
                             "pop_size": prov.get("pop_size"), "generations": prov.get("generations"),
                             "seed": prov.get("seed"), "history": st2.get("history")}
    return out


def tuning_figure(tuning: Mapping[str, Any]) -> bytes | None:
    """Best tuning-path cost J so far against closed-loop evaluations, one line per tuned controller."""
    curves = {k: np.asarray([np.inf if v is None else v for v in t["history"]], dtype=float)
              for k, t in tuning.items() if t.get("history")}
    if not curves:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    for k in ("pid", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc"):
        if k in curves:
            best = np.minimum.accumulate(curves[k])
            ax.plot(np.arange(1, best.size + 1), best, color=_COLOR[k], lw=1.5,
                    label=f"{_LABEL[k]}: {best[0]:.3g} -> {best[-1]:.3g}")
    ax.set_yscale("log")
    ax.set_xlabel("closed-loop evaluations on the tuning path (the start is evaluation 1)")
    ax.set_ylabel("best cost J so far (log scale)")
    ax.set_title("Tuning: every controller, the same cost and number of evaluations", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return figure_to_png(fig)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ratio_figure(summary: Mapping[str, Any], paper_ratios: Mapping[str, float]) -> bytes:
    """Ratio PID / controller of pitch and yaw RMSE per condition, 95 % CI bars, the paper's claim as markers."""
    plt = _plt()
    conds = list(summary)
    kinds = [k for k in ("hnfn_adaptive", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc")
             if any(k in summary[c] for c in conds)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    w = 0.8 / max(len(kinds), 1)
    x = np.arange(len(conds))
    for ax, m, lab in zip(axes, ("pitch_rmse_deg", "yaw_rmse_deg"), ("pitch RMSE", "yaw RMSE")):
        for j, k in enumerate(kinds):
            mean, lo, hi = [], [], []
            for c in conds:
                r = summary[c].get(k, {}).get("ratio_to_pid", {}).get(m, {})
                mu = r.get("mean")
                ci = r.get("ci95") or [None, None]
                mean.append(np.nan if mu is None else mu)
                lo.append(np.nan if mu is None or ci[0] is None else mu - ci[0])
                hi.append(np.nan if mu is None or ci[1] is None else ci[1] - mu)
            xs = x + (j - (len(kinds) - 1) / 2) * w
            ax.bar(xs, mean, w, color=_COLOR[k], label=_LABEL[k], alpha=0.85)
            ax.errorbar(xs, mean, yerr=[lo, hi], fmt="none", ecolor="k", capsize=2, lw=0.8)
        if m in paper_ratios:
            ax.scatter(x, [paper_ratios[m]] * len(x), marker="*", s=90, color="gold", edgecolor="k", zorder=5,
                       label=f"paper's claim ({paper_ratios[m]:.1f}x)")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(1.5, color="k", lw=0.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylim(0.05, 30.0)  # CI bars beyond are cut (the tables give every number)
        ax.set_xticks(x, conds, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{lab}: PID / controller (above 1: better than the PID)", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("ratio (log scale); dashed: the 1.5x goal")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return figure_to_png(fig)


def turn_figure(series: Mapping[str, Mapping[str, np.ndarray]]) -> bytes | None:
    """Pitch and yaw error against time through the first turn of the nominal run, one line per controller."""
    if not series:
        return None
    plt = _plt()
    any_s = next(iter(series.values()))
    t = np.asarray(any_s["t"])
    turn = np.asarray(any_s.get("turning", np.zeros_like(t)), dtype=bool)
    idx = np.flatnonzero(turn)
    if idx.size:
        i0 = idx[0]
        ends = np.flatnonzero(~turn[i0:])
        i1 = i0 + (ends[0] if ends.size else turn.size - i0)
        t0, t1 = max(t[i0] - 15.0, t[0]), min(t[min(i1, t.size - 1)] + 25.0, t[-1])
    else:
        t0, t1 = t[0], t[-1]
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.2), sharex=True)
    for k, s in series.items():
        ts = np.asarray(s["t"])
        sel = (ts >= t0) & (ts <= t1)
        axes[0].plot(ts[sel], np.degrees(np.asarray(s["pitch_error"])[sel]), color=_COLOR.get(k), label=_LABEL.get(k, k), lw=1)
        axes[1].plot(ts[sel], np.degrees(np.asarray(s["yaw_error"])[sel]), color=_COLOR.get(k), lw=1)
    for ax in axes:
        if idx.size:
            ax.axvspan(t[i0], t[min(i1, t.size - 1)], color="0.92", zorder=0)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("pitch error (deg)")
    axes[1].set_ylabel("yaw error (deg)")
    axes[1].set_xlabel("t (s); shaded: the planned turn")
    axes[0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    return figure_to_png(fig)


def _fmt_ci(v: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not v or v.get("mean") is None:
        return "–"
    lo, hi = v.get("ci95") or [None, None]
    if lo is None or hi is None:
        return f"{v['mean']:.{digits}g}"
    return f"{v['mean']:.{digits}g} [{lo:.{digits}g}, {hi:.{digits}g}]"


def comparison_readings(summary: Mapping[str, Any], goal: Mapping[str, Any], missing: Mapping[str, str]) -> list[str]:
    """Sentences that follow the numbers: the goal, the best controller per condition, what is missing."""
    out = []
    for kind, why in (missing or {}).items():
        out.append(f"{_LABEL.get(kind, kind)} is not in this comparison: {why}.")
    for kind, g in (goal.get("controllers") or {}).items():
        per = g["per_condition"]
        fails = [c for c, ok in per.items() if not ok]
        if g["met"]:
            out.append(f"{_LABEL[kind]} beats the PID by at least {goal['factor']:g}x on pitch and yaw RMSE in every "
                       "condition, with the 95 % CI of the ratio above 1.")
        else:
            parts = []
            for c in fails:
                r = summary[c][kind]["ratio_to_pid"]
                parts.append(f"{c} (pitch {_fmt_ci(r['pitch_rmse_deg'], 2)}, yaw {_fmt_ci(r['yaw_rmse_deg'], 2)})")
            out.append(f"Goal not met by {_LABEL[kind]}: below {goal['factor']:g}x or with a CI reaching 1 in "
                       + "; ".join(parts) + ".")
    for cond, block in summary.items():
        for kind, e in block.items():
            if e.get("completed", 0) < e.get("n_seeds", 0):
                out.append(f"{cond}: {_LABEL.get(kind, kind)} stopped early on {e['n_seeds'] - e['completed']} of "
                           f"{e['n_seeds']} seeds (its statistics use the completed runs; the goal counts it as failed).")
    for cond, block in summary.items():
        best = None
        for kind, e in block.items():
            if kind == "pid":
                continue
            r = e.get("ratio_to_pid", {})
            p, y = r.get("pitch_rmse_deg", {}).get("mean"), r.get("yaw_rmse_deg", {}).get("mean")
            if p is None or y is None:
                continue
            score = float(np.sqrt(p * y))
            if best is None or score > best[1]:
                best = (kind, score, p, y)
        if best:
            out.append(f"{cond}: best against the PID {_LABEL[best[0]]} (pitch {best[2]:.2f}x, yaw {best[3]:.2f}x, "
                       "geometric means of the paired ratios).")
    return out


def hand_over_text(runs) -> str:
    """One sentence on the supervisor's hand-overs to the PID fallback (control/supervisor.py), per
    controller and condition where any happened, or "" when no run was supervised."""
    sup = [r for r in runs if r.get("hand_overs") is not None]
    if not sup:
        return ""
    count: dict = {}
    for r in sup:
        c = count.setdefault((r.get("controller"), r.get("condition")), [0, 0, 0])
        c[0] += 1
        c[1] += int(r["hand_overs"] > 0)
        c[2] += int(r["hand_overs"])
    hit = [f"{k} in {cond}: {n_with} of {n} runs ({n_ho} hand-overs)" for (k, cond), (n, n_with, n_ho) in sorted(count.items())
           if n_with]
    ctls = sorted({r.get("controller") for r in sup})
    text = (f"The model-based controllers ({', '.join(ctls)}) fly under a supervisor that hands over to the PID "
            "when their model leaves its trusted domain. ")
    if not hit:
        return text + f"It handed over in none of the {len(sup)} supervised runs."
    quiet = len(sup) - sum(n for (k, cond), (n, n_with, _) in count.items() if n_with)
    return (text + "Hand-overs: " + "; ".join(hit) + f"; none in the other {quiet} supervised runs. "
            "Where they happened, the controller's numbers are largely the PID's.")


def tuning_plant_text(ccfg) -> str:
    """What the tuning evaluations flew, from the run's own settings (``robust_tuning``, ``warm_start``)."""
    from hnfn_auv.sim.comparison import tuning_perturbation_text

    if getattr(ccfg, "robust_tuning", False):
        text = ("each evaluation the mean of J on the nominal plant and on one perturbed plant that no test "
                f"condition has ({tuning_perturbation_text()}), two closed-loop runs")
    else:
        text = "each evaluation one closed-loop run with the nominal plant"
    if getattr(ccfg, "warm_start", False):
        text += "; the PID and the model-based controllers start from their own settings tuned earlier on the nominal plant"
    return text


def comparison_section(comp: Mapping[str, Any], st_dir: Path, cfg, paper_ratios: Mapping[str, float],
                       condition_text: Mapping[str, str], metrics, quick: bool = False) -> Section:
    """The comparison's report section (one call from the report builder)."""
    summary = comp["summary"]
    spec = comp.get("spec", {})
    budget = spec.get("budget", {})
    ccfg = cfg.comparison
    sec = Section(
        "Fair comparison: one objective and budget, conditions that hurt fixed gains, "
        f"{ccfg.seeds} seeds (beyond the paper)",
        paragraphs=[
            f"Every tuned controller was tuned the same way ({budget.get('method') or 'one search'}) with the same cost and "
            f"{budget.get('evaluations')} evaluations on the tuning path '{ccfg.tuning_scenario}', "
            + tuning_plant_text(ccfg) +
            " (PID: nine gains; HNFN: stage 1 from the tuned PID's data on that path, then the stage-2 factors; "
            "model-based controllers: their tunable weights). Test: the seeded zig-zag "
            f"'{ccfg.base_scenario}' ({ccfg.duration or 'full'} s) on a planned reference whose heading and pitch are rate- "
            "and acceleration-limited at half of what the pumps give; angle errors against that plan (it does not depend "
            "on the controller), cross-track and depth errors to the planned point.",
            "Conditions: " + "; ".join(f"{c}: {condition_text.get(c, c)}" for c in summary) + ".",
            f"Each condition is flown on the same {ccfg.seeds} seeds by every controller (the seed draws the path, the "
            "sensor noise and the current). Means with 95 % t intervals over the seeds; ratios are PID / controller per "
            "seed (paired), their geometric mean and 95 % interval."
            + (" Quick run: few seeds, short runs, a tiny tuning budget; a pipeline check, not a result." if quick else ""),
        ],
        readings=comparison_readings(summary, comp.get("goal", {}), spec.get("missing", {})),
    )
    hand = hand_over_text(comp.get("runs", []))
    if hand:
        sec.paragraphs.append(hand)
    sec.figures.append(Figure(ratio_figure(summary, paper_ratios),
                              "Pitch and yaw RMSE ratio to the PID per condition (95 % CI bars); stars: the paper's "
                              "claimed ratios on its own setup (8.1x pitch, 2.0x yaw)."))
    png = tuning_figure(tuning_details(spec))
    if png:
        sec.figures.append(Figure(png, "Tuning-path cost J (best so far) against closed-loop evaluations, every tuned "
                                       "controller (the HNFN's: its stage 2 around stage 1). A curve still falling at the end "
                                       "would mean the budget is too small for that controller."))
    series = {}
    cmp_dir = Path(st_dir) / "comparison"
    for kind in ("pid", "hnfn_adaptive", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc"):
        f = cmp_dir / f"series__{kind}.npz"
        if f.exists():
            with np.load(f) as z:
                series[kind] = {k: z[k] for k in z.files}
    png = turn_figure(series)
    if png:
        sec.figures.append(Figure(png, "Nominal, first seed: pitch and yaw error against the planned reference through "
                                       "the first turn, every controller."))
    kinds = [k for k in ("pid", "hnfn_adaptive", "hnfn_fixed", "hnfn_2dof", "hnfn_mpc")
             if any(k in b for b in summary.values())]
    for m, unit in zip(metrics, ("deg", "deg", "m", "m", "", "")):
        rows = []
        for cond, block in summary.items():
            rows.append([cond] + [_fmt_ci(block.get(k, {}).get(m)) for k in kinds])
        sec.tables.append(Table(f"{m} ({unit or 'fraction'}): mean [95 % CI] over seeds" if unit else
                                f"{m}: mean [95 % CI] over seeds", ["condition"] + [_LABEL[k] for k in kinds], rows))
    for m in ("pitch_rmse_deg", "yaw_rmse_deg"):
        rows = []
        for cond, block in summary.items():
            rows.append([cond] + [_fmt_ci(block.get(k, {}).get("ratio_to_pid", {}).get(m), 3) for k in kinds if k != "pid"])
        sec.tables.append(Table(f"Ratio PID / controller, {m} (paired; above 1: better than the PID)",
                                ["condition"] + [_LABEL[k] for k in kinds if k != "pid"], rows))
    return sec
