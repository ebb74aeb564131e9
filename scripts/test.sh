#!/usr/bin/env bash
# Install everything the tests need into .venv, lint, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh "dev,sb3,fast,plot,ray"
ruff check src tests benchmarks examples
ruff format --check src tests benchmarks examples
mypy  # reads [tool.mypy] in pyproject.toml: src/
python -m pytest -q "$@"
