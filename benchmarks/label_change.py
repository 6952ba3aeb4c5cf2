"""Compare two labellings of the same conditions: what a change of the label rule did.

    python benchmarks/label_change.py --old OLD.parquet --new data/labels.parquet --json PATH

Both files hold label rows (``condition_id``, ``status``, ``iterations``, ``S1_Q3``, e.g.
``data/labels.parquet`` or a summary of an older run's shards). On the conditions both label,
the JSON counts old status against new status, separately for the states whose trunk starts
inside and outside ``psv.trunk_range`` of ``params.yaml`` (the narrowed search of
the PSV's domain in trunk angle), with the IPOPT iterations of each group under either
rule, and how many rows of the inside group differ in any of ``--columns``; it also counts
the conditions only one of them labels.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq

from step_viability.config import load_params
from step_viability.report.leakage import starts_outside_trunk_range
from step_viability.workspace import write_json


def compare(old: pd.DataFrame, new: pd.DataFrame, trunk_range: tuple[float, float],
            columns: list[str]) -> dict[str, Any]:
    """The comparison described in the module docstring, on two label tables."""
    both = old.merge(new, on="condition_id", suffixes=("_old", "_new"))
    outside = starts_outside_trunk_range(both["S1_Q3_new"].to_numpy(), trunk_range)
    groups = {}
    for name, rows in (("inside", both[~outside]), ("outside", both[outside])):
        pairs = Counter(zip(rows["status_old"], rows["status_new"], strict=True))
        differ = pd.Series(False, index=rows.index)
        for column in columns:
            a, b = rows[f"{column}_old"], rows[f"{column}_new"]
            differ |= ~((a == b) | (a.isna() & b.isna()))
        groups[name] = {
            "n": len(rows),
            "status_old_to_new": [{"old": a, "new": b, "n": n}
                                  for (a, b), n in sorted(pairs.items())],
            "iterations_old": int(rows["iterations_old"].sum()),
            "iterations_new": int(rows["iterations_new"].sum()),
            "rows_differing_in_columns": int(differ.sum()),
        }
    return {"columns_compared": columns, "trunk_range": list(trunk_range),
            "n_old": len(old), "n_new": len(new), "n_both": len(both),
            "n_only_old": len(old) - len(both), "n_only_new": len(new) - len(both),
            "groups": groups}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True)
    parser.add_argument("--new", type=Path, required=True)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--columns", nargs="*", default=["status", "iterations"])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    wanted = sorted({"condition_id", "status", "iterations", "S1_Q3", *args.columns})
    old, new = (pq.read_table(path, columns=wanted).to_pandas() for path in (args.old, args.new))
    result = compare(old, new, load_params(args.params).psv.trunk_range, args.columns)
    for name, group in result["groups"].items():
        print(f"{name}: {group['n']} rows, iterations {group['iterations_old']} -> "
              f"{group['iterations_new']}, {group['rows_differing_in_columns']} differ")
        for pair in group["status_old_to_new"]:
            print(f"  {pair['old']:>9} -> {pair['new']:<9} {pair['n']}")
    if args.json:
        write_json(result, args.json)


if __name__ == "__main__":
    main()
