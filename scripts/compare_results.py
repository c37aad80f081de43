"""Compares two results trees table by table: every summary.md line but the wall times,
latencies and per-episode paths, and every results.json's rows (but latency) and claims.

    cp -r results /tmp/regen/results
    python -m torchrl_flowvla.reproduce preset=cpu data_path=D root=/tmp/regen/results steps=[...]
    python scripts/compare_results.py results /tmp/regen/results    # exit 1 if a table moved
"""

import json
import re
import sys
from pathlib import Path

#: lines that name a time, a measured latency or an absolute path, not a result
VOLATILE = re.compile(r"wall time|Wall time|invocation|latency|Per-episode rows|Written by")


def table_lines(path: Path, root: Path) -> list[str]:
    text = path.read_text().replace(str(root.parent) + "/", "")
    return [line for line in text.splitlines() if not VOLATILE.search(line)]


def result_rows(path: Path) -> tuple[list, object]:
    results = json.loads(path.read_text())
    if isinstance(results, list):  # a file of rows only (a training run's results)
        results = {"rows": results}
    rows = [
        r
        for r in results.get("rows", [])
        if not (isinstance(r, dict) and r.get("metric") == "query_latency_ms")
    ]
    return rows, results.get("claims")


def main(a_root: Path, b_root: Path) -> int:
    compared, differ = 0, []
    for a in sorted(a_root.rglob("summary.md")):
        b = b_root / a.relative_to(a_root)
        compared += 1
        if not b.exists() or table_lines(a, a_root) != table_lines(b, b_root):
            differ.append(str(a))
    for a in sorted(a_root.rglob("results.json")):
        if "closed_loop" in a.parts:
            continue
        b = b_root / a.relative_to(a_root)
        compared += 1
        if not b.exists() or result_rows(a) != result_rows(b):
            differ.append(str(a))
    for path in differ:
        print("differs:", path)
    print(f"{compared} files compared, {len(differ)} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
