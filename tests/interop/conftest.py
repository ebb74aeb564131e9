"""The client tests' setup: one torch thread, and a skip (with the reason) for the tests that need
parts of issue 16's env API not merged yet.

Tests marked ``needs_env_api`` use ``obs_type`` on the worlds, the ``collision`` key in reset
infos and ``belief_dtype`` on `BeliefStateWrapper`. Once all three are in, nothing is skipped
here and this hook (with the marker) can go.
"""

from __future__ import annotations

import importlib.util
import inspect

import pytest

from topo_nav_env import grid_v0
from topo_nav_env.core import TeamNavEnv
from topo_nav_env.wrappers import BeliefStateWrapper


def _missing_env_api() -> list[str]:
    missing = []
    if "obs_type" not in inspect.signature(TeamNavEnv.__init__).parameters:
        missing.append("obs_type on the worlds")
    _, infos = grid_v0.parallel_env(size=2).reset(seed=0)
    if "collision" not in infos["robot_0"]:
        missing.append("'collision' in reset infos")
    if "belief_dtype" not in inspect.signature(BeliefStateWrapper.__init__).parameters:
        missing.append("belief_dtype on BeliefStateWrapper")
    return missing


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "needs_env_api: uses issue 16's obs_type / reset-info / belief_dtype API"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    missing = _missing_env_api()
    if not missing:
        return
    skip = pytest.mark.skip(reason="not in this checkout yet: " + ", ".join(missing))
    for item in items:
        if item.get_closest_marker("needs_env_api"):
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Small networks on 2 shared cores: a second thread costs more than it brings."""
    if importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(1)
