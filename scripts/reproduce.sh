#!/usr/bin/env bash
# Rebuilds the paper: every recipe in dependency order, resuming what is cached, then PAPER.md.
#   bash scripts/reproduce.sh preset=cpu data_path=data/tabletop root=results
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 -m torchrl_flowvla.reproduce "$@"
