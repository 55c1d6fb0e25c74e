"""Convergence of the comparison's tuner: best tuning-path cost J against closed-loop evaluations.

For one tuned kind (``pid``, ``hnfn_2dof``, ``hnfn_mpc``) and a few optimiser seeds, tunes it exactly
as the comparison does (:func:`hnfn_auv.sim.comparison.tune_for_comparison`: the same cost, tuning
path, start and box) with the given search and budget, and prints J at checkpoints; ``--out`` keeps
every evaluation's J (JSON). The model-based kinds need an identifier (``--identifier``, e.g. the
shipped ``src/hnfn_auv/control/data/hnfn-unsw-extended.json`` or ``DIR/stages/identifier_extended.json``
of a ``reproduce`` run). Results and the budget chosen from them: docs/control.md, "One tuning
objective and budget for every tuned controller".

    nice -n 10 python benchmarks/tuning_convergence.py --kind pid --seeds 0 1 2
    nice -n 10 python benchmarks/tuning_convergence.py --kind pid --method de --pop-size 8 --generations 7
    # the budget check: the PID with twice the budget, flown on test seeds (paired with the default's)
    nice -n 10 python benchmarks/tuning_convergence.py --kind pid --seeds 0 --generations 80 \
        --fly-seeds 5 --conditions nominal noise_5pct thrust_loss_30pct --out runs/pid_481.json

``--fly-seeds N`` flies each tuned controller on the comparison's first N seeds of ``--conditions``
(``compare-zigzag``, 200 s) and prints its mean pitch / yaw RMSE; ``--out`` keeps the per-run metrics.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def fly(a, cfg, rec, seed) -> list:
    """The tuned controller on the first ``a.fly_seeds`` comparison seeds of each condition."""
    import tempfile
    from pathlib import Path

    from hnfn_auv.io import write_json
    from hnfn_auv.sim import comparison as C

    spec = {a.kind: rec, "identifier": a.identifier or "", "missing": {}}
    runs = []
    with tempfile.TemporaryDirectory() as d:
        write_json(Path(d) / "controllers.json", spec)
        for cond in a.conditions:
            rs = [C.fly_task({"condition": cond, "seed": s, "controller": a.kind, "spec_dir": d,
                              "cfg": cfg.model_dump(mode="json")}) for s in range(a.fly_seeds)]
            runs += rs
            p, y = (C.mean_ci([r[m] for r in rs]) for m in ("pitch_rmse_deg", "yaw_rmse_deg"))
            print(f"  {cond}: pitch RMSE {p['mean']:.4g} {p['ci95']}, yaw RMSE {y['mean']:.4g} {y['ci95']} deg "
                  f"({a.fly_seeds} seeds)", flush=True)
    C._CACHE.clear()
    return runs


def main(argv=None) -> int:
    from hnfn_auv.control.base import read_controller_file
    from hnfn_auv.sim import comparison as C

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=("pid", "hnfn_2dof", "hnfn_mpc"), default="pid")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--method", choices=("cma-es", "de"), default="cma-es")
    ap.add_argument("--pop-size", type=int, default=None, help="default: the comparison's")
    ap.add_argument("--generations", type=int, default=None, help="default: the comparison's")
    ap.add_argument("--identifier", default=None, help="identifier JSON of the model-based kinds")
    ap.add_argument("--out", default=None, help="write every evaluation's J here (JSON)")
    ap.add_argument("--fly-seeds", type=int, default=0, help="fly the tuned controller on this many test seeds")
    ap.add_argument("--conditions", nargs="+", default=["nominal"])
    a = ap.parse_args(argv)
    if a.kind != "pid" and not a.identifier:
        ap.error(f"--identifier is required for {a.kind}")
    over = {k: v for k, v in (("pop_size", a.pop_size), ("generations", a.generations)) if v is not None}
    out = {}
    for seed in a.seeds:
        cfg = C.ComparisonConfig(tuning_method=a.method, tuning_seed=seed, **over)
        t0 = time.perf_counter()
        if a.kind == "pid":
            base, _ = read_controller_file("pid-default")
            rec = C._tune_pid(cfg, base)
        else:
            rec = C._tune_model_based(cfg, a.kind, a.identifier)
        wall = time.perf_counter() - t0
        best = np.minimum.accumulate(np.array([np.inf if v is None else v for v in rec["history"]]))
        marks = sorted({n for n in (32, 64, 128, 161, 241, 481) if n <= best.size} | {best.size})
        print(f"{a.kind} {a.method} seed {seed}: {rec['evaluations']} evaluations, {wall:.0f} s; best J "
              + ", ".join(f"{best[n - 1]:.4g} @ {n}" for n in marks), flush=True)
        out[str(seed)] = {"evaluations": rec["evaluations"], "wall_s": wall, "history": rec["history"],
                          "budget": cfg.budget().describe(), "runs": fly(a, cfg, rec, seed) if a.fly_seeds else []}
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"kind": a.kind, "method": a.method, "runs": out}, fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
