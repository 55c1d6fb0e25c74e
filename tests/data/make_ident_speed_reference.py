"""Write ident_speed_reference.json: what main at commit 5c8d8f2 computed (before the speed work)
for tests/test_ident_speed.py. Run with that checkout's src first on PYTHONPATH:

    PYTHONPATH=<checkout of 5c8d8f2>/src python tests/data/make_ident_speed_reference.py
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_ident_speed import quick_paper_numbers, small_product_fit  # noqa: E402

if __name__ == "__main__":
    from hnfn_auv.ident.experiments import identify_paper

    model, _ = small_product_fit()
    doc = {"source": "hnfn-auv main at 5c8d8f2, tests/data/make_ident_speed_reference.py",
           "product_fit": model.to_dict(), "quick": quick_paper_numbers(identify_paper(quick=True, input_sets=("paper", "extended")))}
    Path(__file__).with_name("ident_speed_reference.json").write_text(json.dumps(doc, indent=0) + "\n")
