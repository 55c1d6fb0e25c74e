"""Regenerate the shipped UNSW plant model of the model-based controllers from the current identifier.

    .venv/bin/python scripts/regenerate_shipped_model.py               # run reproduce's identification stage (~3.5 min idle)
    .venv/bin/python scripts/regenerate_shipped_model.py --from DIR    # take it from a finished `hnfn-auv reproduce --out DIR`
    .venv/bin/python scripts/regenerate_shipped_model.py --check [--from DIR]   # only say whether the shipped file is current

``src/hnfn_auv/control/data/hnfn-unsw-extended.json`` (named by the shipped ``hnfn_2dof-default.toml`` and
``hnfn_mpc-default.toml``) must be the model the identification stage of ``hnfn-auv reproduce`` makes
(``DIR/stages/identifier_extended.json``), so that the shipped controllers fly the model the comparison
tunes and flies. The file is copied byte for byte (after checking that it loads as a CoupledIdentifier),
written atomically. Run it whenever the identifier's defaults change (docs/control.md, "Files, builders,
tuning").
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "hnfn_auv" / "control" / "data" / "hnfn-unsw-extended.json"


def model_from_reproduce(out: Path) -> Path:
    """DIR/stages/identifier_extended.json of a reproduce run whose identification stage finished."""
    from hnfn_auv.io import read_json

    state = out / "stages" / "state.json"
    path = out / "stages" / "identifier_extended.json"
    if not state.is_file() or not read_json(state).get("done", {}).get("identification"):
        raise SystemExit(f"{out}: not a reproduce output whose identification stage finished ({state})")
    if not path.is_file():
        raise SystemExit(f"{path}: missing")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", type=Path, default=None, help="a finished `hnfn-auv reproduce --out DIR` folder")
    ap.add_argument("--check", action="store_true", help="only compare; exit status 1 if the shipped file differs")
    args = ap.parse_args(argv)
    from hnfn_auv.ident.identifier import CoupledIdentifier
    from hnfn_auv.io import atomic_write_bytes

    with tempfile.TemporaryDirectory() as tmp:
        if args.src is not None:
            path = model_from_reproduce(args.src)
        else:
            from hnfn_auv.sim.reproduce import reproduce

            reproduce(Path(tmp) / "repro", stop_after="identification")
            path = model_from_reproduce(Path(tmp) / "repro")
        data = path.read_bytes()
        CoupledIdentifier.load(str(path))  # a file the controllers can load
    same = SHIPPED.is_file() and SHIPPED.read_bytes() == data
    if args.check:
        print(f"{SHIPPED}: {'current' if same else 'differs from ' + str(path)}")
        return 0 if same else 1
    if same:
        print(f"{SHIPPED}: already current")
        return 0
    atomic_write_bytes(SHIPPED, data)
    print(f"{SHIPPED}: written from {path} ({len(data)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
