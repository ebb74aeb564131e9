#!/usr/bin/env bash
# Create .venv (if missing) and install topo-nav with the given extras. Sourced by the other scripts.
# TORCH_SPEC picks the torch build installed before the extras that need torch ([sb3], [interop];
# default: the CPU wheel torch==2.13.0; set TORCH_SPEC="" to let pip resolve torch itself); the
# extras are then installed with torch held at that build. VENV picks the venv (default .venv);
# PINS adds requirement specifiers installed with the package (e.g. "pettingzoo==1.24.3").
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
extras="${1:-dev}"
venv="${VENV:-$root/.venv}"
pins="${PINS:-}"
torch_spec="${TORCH_SPEC-torch==2.13.0}"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
fi
stamp="$venv/.topo-nav-$(echo "$extras $pins" | tr ' ,=<>' '-----')"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
    constraints=()
    if [[ "$extras" == *sb3* || "$extras" == *interop* ]] && [ -n "$torch_spec" ]; then
        "$venv/bin/pip" install -q "$torch_spec"
        echo "$torch_spec" >"$venv/torch-constraint.txt"
        constraints=(-c "$venv/torch-constraint.txt")  # no extra may pull another torch
    fi
    # shellcheck disable=SC2086  # PINS is a list of specifiers
    "$venv/bin/pip" install -q "${constraints[@]}" -e "$root[$extras]" $pins
    touch "$stamp"
fi
export PATH="$venv/bin:$PATH"
