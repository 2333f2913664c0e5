"""The full-protocol Table 1 read back from committed cell files, computing nothing.

The full protocol (256², 6000 + 1000 iterations, all 21 benchmark objects × Opt_1, Opt_2, Opt_3 and
Classic) takes hours on a 2-core machine, so it is built in parts: ``mi-svbrdf evaluate --set
benchmark --no-fig8 --out OUT`` writes one JSON file per cell under ``OUT/runs/<object>/`` as it
finishes, and those files are committed under ``docs/table1_full/runs/``. This script builds the
table from them (:func:`mi_svbrdf.evaluation.table1.table_from_runs`), refusing a folder that mixes
code, weights or settings, and says how many objects each row averages.

    .venv/bin/python benchmarks/full_table.py                       # docs/table1_full/runs
    .venv/bin/python benchmarks/full_table.py --runs A/runs B/runs --json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mi_svbrdf.evaluation.table1 import (COLUMNS, ROWS, TITLES, format_value,  # noqa: E402
                                         table_from_runs, table_markdown)


def markdown(t: dict) -> str:
    """The table, with how many objects each row averages."""
    return table_markdown(t["rows"], t["counts"])


def per_object_markdown(t: dict) -> str:
    lines = ["| object | mode | " + " | ".join(TITLES[c] for c in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 2) + "|"]
    for obj, rows in t["per_object"].items():
        for r in ROWS:
            if r in rows:
                lines.append(f"| {obj} | {r} | " + " | ".join(format_value(rows[r].get(c), c) for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", default=[str(ROOT / "docs" / "table1_full" / "runs")],
                    help="folders of cell files (<object>/<cell>.json)")
    ap.add_argument("--per-object", action="store_true", help="also the table of every object")
    ap.add_argument("--json", action="store_true", help="print the result as JSON on the last line")
    a = ap.parse_args(argv)
    for r in a.runs:
        if not Path(r).is_dir():
            ap.error(f"--runs {r}: no such folder")
    try:
        t = table_from_runs(a.runs)
    except ValueError as e:
        ap.error(str(e))
    print(f"code {t['code']}, prior {str(t['prior_sha1'])[:12]}; {len(t['complete'])} objects complete: "
          f"{', '.join(t['complete']) or '-'}")
    print(markdown(t))
    if a.per_object:
        print(per_object_markdown(t))
    if a.json:
        print(json.dumps(t, default=float))


if __name__ == "__main__":
    main()
