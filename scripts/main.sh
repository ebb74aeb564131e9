#!/usr/bin/env bash
# Install topo-nav into .venv and run the quick-start demo.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh "dev"
python -m topo_nav_env.demo "$@"
