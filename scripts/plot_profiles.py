"""Overlay the held-out v-MSE profiles of tabletop_vla runs (paper coordinate, OpenPI tau on top).

python scripts/plot_profiles.py results=[RUN_A/results.json,RUN_B/results.json] out=profiles.png
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.pyplot as plt

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.evaluation.figures import plot_velocity_profiles
from torchrl_flowvla.io import save_figure


def main() -> None:
    # results: the results.json files of tabletop_vla runs
    args = script_options({"results": REQUIRED, "out": REQUIRED}, __doc__)
    args.results = args.results if isinstance(args.results, list) else [args.results]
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
