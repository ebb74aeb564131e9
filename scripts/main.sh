#!/usr/bin/env bash
# Install topo-nav into .venv, train CQL on the 3x3 grid and write its learning curves
# (runs/quickstart/metrics.csv, summary.json and curves.png).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh "plot"
topo-nav train --env grid-3x3 --algo cql --steps 100000 --seed 0 --out runs/quickstart "$@"
topo-nav plot runs/quickstart
