"""topo_nav_env: team navigation worlds on topological maps as PettingZoo environments.

Importing the package registers the worlds with PettingZoo's env registry (PettingZoo >= 1.27;
older versions have none, and the world modules below are the way in)::

    pettingzoo.make("parallel", "topo_nav/grid-v0", size=3)
    pettingzoo.make("aec", "topo_nav/maze-v0")
    pettingzoo.make("parallel", "topo_nav/warehouse-v0", num_robots=3)

Each world module (`grid_v0`, `maze_v0`, `topo_v0`, `warehouse_v0`) has `env()` (AEC),
`parallel_env()` and `raw_env`; `env.unwrapped.rules` is the reward rule every stepper reads
(`topo_nav_env.rules`), `env.unwrapped.model` the exact team Markov game (`topo_nav_env.model`),
solved by `topo_nav_env.solve` and stepped in batches by `topo_nav_env.vector.VectorTeamEnv`.
`topo_nav_env.planners` has the reference policies (the prioritised planner where V* is out of
reach; Q*-MLS and QMDP on the belief under sensor noise) and their Monte-Carlo evaluation on
common random numbers.

Envs pickle (for worker processes); unpickling an env, like any pickle, runs whatever code the
pickle names, so unpickle only what you or a source you trust pickled.
"""

from typing import Any

try:
    from pettingzoo import register
except ImportError:  # PettingZoo < 1.27: no env registry

    def register(*args: Any, **kwargs: Any) -> None:
        """Nothing to register with: `pettingzoo.make` needs PettingZoo >= 1.27."""


from topo_nav_env import grid_v0, maze_v0, solve, topo_v0, vector, warehouse_v0
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import MapLimits, TopologicalMap
from topo_nav_env.model import TabularModel, build_team_model
from topo_nav_env.planners import QMDP, MonteCarloEvaluation, QStarMLS, evaluate_monte_carlo
from topo_nav_env.rules import TeamRules

WORLDS = {
    "grid-v0": grid_v0,
    "maze-v0": maze_v0,
    "topo-v0": topo_v0,
    "warehouse-v0": warehouse_v0,
}
for _name, _module in WORLDS.items():
    register("parallel", f"topo_nav/{_name}", entry_point=_module.parallel_env)
    register("aec", f"topo_nav/{_name}", entry_point=_module.env)

__all__ = [
    "QMDP",
    "WORLDS",
    "MapLimits",
    "MonteCarloEvaluation",
    "QStarMLS",
    "TabularModel",
    "TeamNavEnv",
    "TeamRules",
    "TopologicalMap",
    "World",
    "build_team_model",
    "evaluate_monte_carlo",
    "grid_v0",
    "maze_v0",
    "planners",
    "solve",
    "topo_v0",
    "vector",
    "warehouse_v0",
]
__version__ = "0.1.0"
