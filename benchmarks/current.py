"""The model-based controllers in a strong current: the comparison's runs with the controllers' own counters.

Flies (condition, seed, controller) runs of the comparison (``hnfn_auv.sim.comparison``: its
scenarios, seeds, tuned controllers and metrics) from a ``controllers.json`` written by a full
``hnfn-auv reproduce`` (``DIR/stages/comparison/controllers.json``; its ``identifier`` path is
replaced by ``--identifier`` when given), optionally with settings of the model-based controllers
overridden (``--set current.enabled=false``), and prints the paired ratios PID / controller with
their 95 % CI, the cross-track RMSE, and the current estimate's counters and error against the
true current at the end of each run::

    nice -n 10 python benchmarks/current.py --spec DIR/stages/comparison/controllers.json \\
        --identifier DIR/stages/identifier_extended.json --conditions strong_current nominal --seeds 3

Writes every run's numbers to ``--out`` (JSON). docs/control.md, "Model-based control in a strong current".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np


def _set(d: dict, key: str, value: str) -> None:
    *path, last = key.split(".")
    for k in path:
        d = d.setdefault(k, {})
    try:
        d[last] = json.loads(value)
    except json.JSONDecodeError:
        d[last] = value


def _run(task):
    from hnfn_auv.sim.comparison import ComparisonConfig, condition_scenario, fly_task
    from hnfn_auv.sim.runner import build_plant

    out = fly_task(task)
    cfg = ComparisonConfig(**task["cfg"])
    sc = condition_scenario(task["condition"], task["seed"], cfg)
    cur = build_plant(sc).current
    out["true_current_end"] = np.asarray(cur.velocity_ned(float(sc.duration)), dtype=float)[:2].tolist()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", required=True, help="controllers.json of a full reproduce (stages/comparison/)")
    ap.add_argument("--identifier", default=None, help="model file to use instead of the spec's identifier path")
    ap.add_argument("--conditions", nargs="+", default=["strong_current", "nominal"])
    ap.add_argument("--controllers", nargs="+", default=["pid", "hnfn_2dof", "hnfn_mpc"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=200.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override a setting of both model-based controllers (JSON value), e.g. current.enabled=false")
    ap.add_argument("--out", default=None, help="JSON file of every run")
    a = ap.parse_args(argv)

    from hnfn_auv.sim.comparison import COMPARISON_METRICS, ComparisonConfig, summarise

    spec = json.loads(Path(a.spec).read_text())
    if a.identifier:
        spec["identifier"] = str(Path(a.identifier).resolve())
    for kv in a.set:
        k, v = kv.split("=", 1)
        for kind in ("hnfn_2dof", "hnfn_mpc"):
            if kind in spec:
                _set(spec[kind]["settings"], k, v)
    tmp = Path(tempfile.mkdtemp(prefix="current_bench_"))
    (tmp / "controllers.json").write_text(json.dumps(spec))
    cfg = ComparisonConfig(seeds=max(2, a.seeds), duration=a.duration, conditions=tuple(a.conditions),
                           controllers=tuple(a.controllers))
    tasks = [{"condition": c, "seed": s, "controller": k, "spec_dir": str(tmp), "cfg": cfg.model_dump(mode="json"),
              "adaptation": {}, "keep_series": False, "stats": True}
             for k in a.controllers for c in a.conditions for s in range(a.seeds)]
    t0 = time.time()
    load0 = os.getloadavg()[0]
    with ProcessPoolExecutor(a.workers) as ex:
        runs = list(ex.map(_run, tasks))
    wall = time.time() - t0
    summary = summarise(runs, cfg)
    print(f"{len(runs)} runs in {wall:.0f} s, load {load0:.1f} -> {os.getloadavg()[0]:.1f}; overrides {a.set}")
    for cond, block in summary.items():
        for kind, e in block.items():
            line = [f"{cond:15s} {kind:10s} done {e['completed']}/{e['n_seeds']}"]
            for m in ("pitch_rmse_deg", "yaw_rmse_deg", "cross_track_rmse_m"):
                line.append(f"{m.split('_')[0]} {e[m]['mean']:.3g}")
            r = e.get("ratio_to_pid")
            if r:
                for m in ("pitch_rmse_deg", "yaw_rmse_deg"):
                    lo, hi = r[m]["ci95"]
                    line.append(f"ratio {m.split('_')[0]} {r[m]['mean']:.3g} [{lo:.3g}, {hi:.3g}]" if lo is not None
                                else f"ratio {m.split('_')[0]} {r[m]['mean']}")
            print("  ".join(line))
    for r in runs:
        st = r.get("stats") or {}
        if "current_switch_ons" in st:
            c, tc = st["current_estimate_ne"], r["true_current_end"]
            err = math.hypot(c[0] - tc[0], c[1] - tc[1])
            print(f"  {r['condition']:15s} {r['controller']:10s} seed {r['seed']}: switch-ons {st['current_switch_ons']}, "
                  f"active {st['current_active_samples']}, estimate ({c[0]:+.3f}, {c[1]:+.3f}) true ({tc[0]:+.3f}, {tc[1]:+.3f}) "
                  f"error {err:.3f} m/s (std {st['current_std']:.3f}, threshold {st['current_threshold']:.3f}); "
                  f"outside domain {st.get('outside_state_domain_samples')}, at command limit {st.get('at_command_limit_samples')}, "
                  f"untrusted {st.get('untrusted_responses')}; cross-track {r['cross_track_rmse_m']:.2f} m")
    for r in runs:
        st = r.get("stats") or {}
        if "hand_overs" in st:
            print(f"  {r['condition']:15s} {r['controller']:10s} seed {r['seed']}: hand-overs {st['hand_overs']}, hand-backs "
                  f"{st['hand_backs']}, on the fallback {st['supervisor_fallback_samples']} samples, switches "
                  f"{[(round(t, 1), k) for t, k in st['switches']]}")
    if a.out:
        Path(a.out).write_text(json.dumps({"runs": runs, "summary": summary, "wall_s": wall, "load_start": load0,
                                           "overrides": a.set, "metrics": list(COMPARISON_METRICS)}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
