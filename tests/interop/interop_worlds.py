"""What the client tests share: the worlds, the observation formats, short episodes, examples."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from topo_nav_env import WORLDS

ROOT = Path(__file__).resolve().parents[2]
MAX_CYCLES = 25  # short episodes: every test sees truncation or termination
FLOAT_TYPES = ("one_hot", "coords")
# ``None``: the world's default (``"pose"``), so those cases run before ``obs_type`` exists
OBS_TYPES = [None, *FLOAT_TYPES]
NAMES = sorted(WORLDS)


def make_world(name: str, obs_type: str | None = None, *, aec: bool = False, **kwargs):
    """World `name` (parallel, or AEC with ``aec=True``), short episodes, its default map."""
    if obs_type is not None:
        kwargs["obs_type"] = obs_type
    module = WORLDS[name]
    return (module.env if aec else module.parallel_env)(max_cycles=MAX_CYCLES, **kwargs)


def load_example(name: str) -> ModuleType:
    """``examples/<name>.py`` as module `name` (the examples are scripts, not a package); in
    `sys.modules`, so what it defines pickles (BenchMARL pickles its task)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
