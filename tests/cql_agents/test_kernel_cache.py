"""numba's on-disk cache and kernels that span modules: an edit to one kernel module recompiles
the kernels of the others that inline or call it (numba alone would load their old code)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("numba")

SRC = Path(__file__).resolve().parents[2] / "src"
# the env's buffered draw: env_kernel.env_uniform calls arrays.buffered_uniform
DRAW = (
    "import numpy as np; from cql_agents.fast import env_kernel; "
    "print(env_kernel.env_uniform(np.random.default_rng(0), np.zeros(4), "
    "np.zeros(6, dtype=np.int64), 4))"
)


def draw(root: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run(
        [sys.executable, "-c", DRAW], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.split()[-1])


def test_an_edited_kernel_module_recompiles_the_kernels_that_use_it(tmp_path):
    for package in ("cql_agents", "topo_nav_env"):
        shutil.copytree(SRC / package, tmp_path / package, ignore=shutil.ignore_patterns("*.nb?"))
    first = draw(tmp_path)
    cached = sorted(
        p.name for p in (tmp_path / "cql_agents" / "fast" / "__pycache__").glob("*.nbi")
    )
    assert any(name.startswith("env_kernel.env_uniform") for name in cached)
    assert draw(tmp_path) == first  # from the cache
    arrays = tmp_path / "cql_agents" / "fast" / "arrays.py"
    text = arrays.read_text()
    assert text.count("    return buf[i]\n") == 1
    arrays.write_text(text.replace("    return buf[i]\n", "    return buf[i] + 1.0\n"))
    assert draw(tmp_path) == first + 1.0  # env_kernel.py is unchanged, its cached code stale
