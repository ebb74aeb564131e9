#!/usr/bin/env bash
# Create .venv (if missing) and install topo-nav with the given extras. Sourced by the other scripts.
# TORCH_SPEC picks the torch build installed before the [sb3] extra (default: the CPU wheel
# torch==2.13.0; set TORCH_SPEC="" to let pip resolve torch itself).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
extras="${1:-dev}"
venv="${VENV:-$root/.venv}"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
fi
stamp="$venv/.topo-nav-$(echo "$extras" | tr ',' '-')"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
    if [[ "$extras" == *sb3* ]] && [ -n "${TORCH_SPEC-torch==2.13.0}" ]; then
        "$venv/bin/pip" install -q "${TORCH_SPEC-torch==2.13.0}"
    fi
    "$venv/bin/pip" install -q -e "$root[$extras]"
    touch "$stamp"
fi
export PATH="$venv/bin:$PATH"
