"""Speed of the paper's identification experiments: ``identify_paper()`` and the full ``reproduce``'s
identification stage, this checkout beside a baseline checkout (e.g. main), in one run.

    python benchmarks/ident_paper_speed.py [--baseline-src DIR] [--what paper,stage] [--json out.json]

``--what``: ``paper`` = ``identify_paper()`` with its defaults (three input sets, the full fits),
``stage`` = ``reproduce(out, stop_after="identification")`` (the input sets the comparison trains,
figures and files included; its time is the stage's entry in ``stages/state.json``).
``--baseline-src DIR``: a checkout (its ``src/`` is put first on ``PYTHONPATH``) measured the same
way in a subprocess, one after the other (never at the same time: two cores), with its own numba
cache (``NUMBA_CACHE_DIR`` under the output folder; the checkout is not written to). The compiled
kernels of both are warmed first (a quick run each), so no compilation is timed.
Each measurement reports wall time, CPU time of the process and its worker processes, the load
average before and after, and a digest of every model and number (``identical`` = the two
checkouts gave the same models and tables, bit for bit). Numbers: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def measure(what: str, work: Path) -> dict:
    """One measurement in this process (the checkout on ``sys.path``)."""
    import numpy as np

    load0 = os.getloadavg()
    t0, c0 = time.perf_counter(), _cpu()
    if what == "warm":
        from hnfn_auv.ident.experiments import identify_paper

        identify_paper(quick=True, input_sets=("paper", "extended"))
        out = {}
    elif what == "paper":
        from hnfn_auv.ident.experiments import identify_paper

        res = identify_paper()
        out = {"models": {k: _digest(m.to_dict()) for k, m in res.models.items()},
               "tables": _digest({"by_set": res.by_input_set, "frozen": res.frozen}),
               "predictions": _digest({"|".join(k): np.asarray(v).tobytes().hex() for k, v in sorted(res.predictions.items())}),
               "timing_s": res.timing_s}
    elif what == "stage":
        from hnfn_auv.sim.reproduce import reproduce

        d = work / "reproduce"
        reproduce(d, force=True, progress=False, stop_after="identification")
        st = d / "stages"
        ident = json.loads((st / "identification.json").read_text())
        out = {"models": {f.stem: _digest(json.loads(f.read_text())) for f in sorted(st.glob("identifier*.json"))},
               "tables": _digest({"identification": ident["identification"], "by_input_set": ident["by_input_set"]}),
               "stage_s": json.loads((st / "state.json").read_text())["timing_s"]["identification"],
               "timing_s": ident["timing_s"]}
    else:
        raise SystemExit(f"--what: expected paper or stage, got {what!r}")
    out.update(wall_s=time.perf_counter() - t0, cpu_s=_cpu() - c0, load_before=load0, load_after=os.getloadavg())
    return out


def _in_subprocess(src: Path, what: str, work: Path, own_cache: bool) -> dict:
    """``measure`` in a fresh interpreter importing ``src/src`` (each measurement loads its compiled
    kernels from the cache, as a user's run does); ``own_cache``: a numba cache under ``work``."""
    env = {**os.environ, "PYTHONPATH": str(src / "src")}
    if own_cache:
        env["NUMBA_CACHE_DIR"] = str(work / "numba-cache")
    code = ("import json, sys; sys.path.insert(0, %r); from ident_paper_speed import measure; from pathlib import Path; "
            "print('RESULT ' + json.dumps(measure(%r, Path(%r))))" % (str(HERE), what, str(work)))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode or not line:
        raise SystemExit(f"baseline run failed ({src}):\n{r.stderr[-3000:]}")
    return json.loads(line[-1][len("RESULT "):])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-src", type=Path, default=None, help="a baseline checkout (its src/ is imported), e.g. main")
    ap.add_argument("--what", default="paper,stage", help="comma-separated: paper, stage")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--skip-warm", action="store_true", help="the numba caches are warm already")
    a = ap.parse_args(argv)
    whats = [w.strip() for w in a.what.split(",") if w.strip()]
    results: dict = {"date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="ident-speed-") as tmp:
        tmp = Path(tmp)
        runs = [("this", HERE.parent)] + ([("baseline", a.baseline_src.resolve())] if a.baseline_src else [])
        for name, src in runs:
            work = tmp / name
            work.mkdir()
            run = (lambda w, s=src, n=name: _in_subprocess(s, w, work, own_cache=n != "this"))
            if not a.skip_warm or name != "this":
                run("warm")
            for w in whats:
                r = run(w)
                results.setdefault(w, {})[name] = r
                print(f"{w:6s} {name:9s} wall {r['wall_s']:7.1f} s  cpu {r['cpu_s']:7.1f} s"
                      + (f"  stage {r['stage_s']:.1f} s" if "stage_s" in r else "")
                      + f"  load {r['load_before'][0]:.2f} -> {r['load_after'][0]:.2f}", flush=True)
    for w in whats:
        if "baseline" in results[w]:
            t, b = results[w]["this"], results[w]["baseline"]
            same = t["models"] == b["models"] and t["tables"] == b["tables"] and t.get("predictions") == b.get("predictions")
            results[w]["identical"] = same
            print(f"{w}: models, tables{' and predictions' if 'predictions' in t else ''} identical to the baseline: {same}")
    if a.json:
        from hnfn_auv.io import write_json

        write_json(a.json, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
