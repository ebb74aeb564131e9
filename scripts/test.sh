#!/usr/bin/env bash
# Install everything the tests need into .venv, lint, then run the whole test suite; then run the
# worlds' suite once more on the oldest supported PettingZoo, Gymnasium and NumPy.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh "dev,sb3,fast,plot,ray,interop"
ruff check src tests benchmarks examples
ruff format --check src tests benchmarks examples
mypy  # reads [tool.mypy] in pyproject.toml: src/
python -m pytest -q -n auto --dist loadfile "$@"  # a worker per core, a file per worker

# The floors: pyproject's ">=" pins of the core dependencies as "==", in a light second venv
# (.venv-floor, no torch). PettingZoo < 1.27 has no env registry: the tests of pettingzoo.make
# skip themselves there.
floors="$(python - <<'PY'
import re
import tomllib

with open("pyproject.toml", "rb") as f:
    dependencies = tomllib.load(f)["project"]["dependencies"]
print(" ".join(re.sub(r">=", "==", d) for d in dependencies))
PY
)"
VENV="$PWD/.venv-floor" PINS="$floors" bash scripts/setup.sh dev
.venv-floor/bin/python -m pytest -q -n auto --dist loadfile tests/topo_nav_env
