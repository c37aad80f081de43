"""Overlay the held-out v-MSE profiles of tabletop_vla runs (paper coordinate, OpenPI tau on top).

python scripts/plot_profiles.py RUN_A/results.json RUN_B/results.json --out profiles.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.pyplot as plt

from torchrl_flowvla.evaluation.figures import plot_velocity_profiles
from torchrl_flowvla.io import save_figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="results.json files of tabletop_vla runs")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    profiles = []
    for path in args.results:
        data = json.loads(Path(path).read_text())
        rows = [r for r in data["rows"] if r["metric"] == "heldout_v_mse"]
        if not rows:
            raise SystemExit(f"{path} holds no heldout_v_mse rows")
        label = f"{data['schedule']} ({data['steps']} steps)"
        profiles.append(
            (label, [r["t"] for r in rows], [r["value"] for r in rows], [r["sem"] for r in rows])
        )
    plot_velocity_profiles(ax, profiles)
    fig.tight_layout()
    save_figure(fig, args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
